# Shared by scripts/rosmotor and scripts/test: create or refresh .venv.
# The environment is rebuilt only when the pins or the package metadata change.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
PY="${ROSMOTOR_PYTHON:-python3}"

# The real `ros2` command line, for the tests that use it (not on any registry here).
ROS2CLI_WHEELS="${ROSMOTOR_ROS2CLI_WHEELS:-$ROOT/../shared/ros2cli/wheels}"

rosmotor_env() {
    local stamp wheels=()
    if [ -d "$ROS2CLI_WHEELS" ]; then
        wheels=("$ROS2CLI_WHEELS"/*.whl)
    fi
    stamp="$( (cat "$ROOT/requirements.txt" "$ROOT/constraints.txt" "$ROOT/setup.py" \
        "$ROOT/setup.cfg" "$ROOT/package.xml"; printf '%s\n' "${wheels[@]##*/}") \
        | sha256sum | cut -d' ' -f1)"
    if [ -x "$VENV/bin/python" ] && [ "$(cat "$VENV/.rosmotor-stamp" 2>/dev/null)" = "$stamp" ]; then
        return 0
    fi
    echo "rosmotor: setting up $VENV (pinned packages) ..." >&2
    [ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
    "$VENV/bin/python" -m pip install -q --disable-pip-version-check \
        -r "$ROOT/requirements.txt" -c "$ROOT/constraints.txt" >&2
    if [ "${#wheels[@]}" -gt 0 ]; then
        # Their dependencies are pinned in requirements.txt.
        "$VENV/bin/python" -m pip install -q --disable-pip-version-check --no-deps \
            "${wheels[@]}" >&2
    fi
    "$VENV/bin/python" -m pip install -q --disable-pip-version-check --no-deps \
        --no-build-isolation -e "$ROOT" >&2
    echo "$stamp" > "$VENV/.rosmotor-stamp"
}

# DDS traffic stays on loopback unless the user widened it on purpose.
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
