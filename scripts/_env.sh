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

# Debian's chromium and its driver, for the browser test of report.html
# (test/test_html_report.py). Installed where missing when we are root (CI); elsewhere the
# test says what is missing. apt's lists are fetched only when the first try fails.
rosmotor_browser() {
    [ -x /usr/bin/chromium ] && [ -x /usr/bin/chromedriver ] && return 0
    if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null 2>&1; then
        echo "rosmotor: chromium or chromium-driver is missing (install them as root:" \
            "apt-get install chromium chromium-driver); the browser test needs them" >&2
        return 0
    fi
    echo "rosmotor: installing Debian's chromium and chromium-driver (browser test) ..." >&2
    local log apt=(apt-get -y -q -o DPkg::Lock::Timeout=300)
    log="$(mktemp)"
    if ! { DEBIAN_FRONTEND=noninteractive "${apt[@]}" install chromium chromium-driver \
                >"$log" 2>&1 \
            || { "${apt[@]}" update >>"$log" 2>&1 \
                && DEBIAN_FRONTEND=noninteractive "${apt[@]}" install chromium \
                    chromium-driver >>"$log" 2>&1; }; }; then
        echo "rosmotor: apt-get could not install chromium chromium-driver; its last lines:" >&2
        tail -n 5 "$log" >&2
    fi
    rm -f "$log"
}

# DDS traffic stays on loopback unless the user widened it on purpose.
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
