# Shared by scripts/rosmotor and scripts/test: create or refresh .venv.
# The environment is rebuilt only when the pins or the package metadata change.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
PY="${ROSMOTOR_PYTHON:-python3}"

# The real `ros2` command line, for the tests that use it (not on any registry here).
ROS2CLI_WHEELS="${ROSMOTOR_ROS2CLI_WHEELS:-$ROOT/../shared/ros2cli/wheels}"

# The installer: uv, pinned, where it installs (about three times as fast as pip into an
# empty .venv: it downloads in parallel and byte-compiles on every core); pip otherwise.
UV_PIN="uv==0.13.8"

_install() {
    # pip's "install" arguments, through uv if it is there and succeeds, else through pip.
    local links=()
    if [ -x "$VENV/bin/uv" ]; then
        # uv does not read pip's configuration: pass on its extra wheel folder, if any.
        if [ -n "${PIP_FIND_LINKS:-}" ] && [ -d "$PIP_FIND_LINKS" ]; then
            links=(--find-links "$PIP_FIND_LINKS")
        fi
        if "$VENV/bin/uv" pip install -q --python "$VENV/bin/python" --compile-bytecode \
                "${links[@]}" "$@" >&2; then
            return 0
        fi
        echo "rosmotor: uv could not install it; trying pip" >&2
    fi
    "$VENV/bin/python" -m pip install -q --disable-pip-version-check "$@" >&2
}

rosmotor_env() {
    local stamp wheels=()
    if [ -d "$ROS2CLI_WHEELS" ]; then
        wheels=("$ROS2CLI_WHEELS"/*.whl)
    fi
    stamp="$( (cat "$ROOT/requirements.txt" "$ROOT/constraints.txt" "$ROOT/setup.py" \
        "$ROOT/setup.cfg" "$ROOT/package.xml"; printf '%s\n' "${wheels[@]##*/}" "$UV_PIN") \
        | sha256sum | cut -d' ' -f1)"
    if [ -x "$VENV/bin/python" ] && [ "$(cat "$VENV/.rosmotor-stamp" 2>/dev/null)" = "$stamp" ]; then
        return 0
    fi
    echo "rosmotor: setting up $VENV (pinned packages) ..." >&2
    [ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
    "$VENV/bin/python" -m pip install -q --disable-pip-version-check "$UV_PIN" >&2 \
        || echo "rosmotor: $UV_PIN could not be installed; installing with pip" >&2
    _install -r "$ROOT/requirements.txt" -c "$ROOT/constraints.txt"
    if [ "${#wheels[@]}" -gt 0 ]; then
        # Their dependencies are pinned in requirements.txt.
        _install --no-deps "${wheels[@]}"
    fi
    _install --no-deps --no-build-isolation -e "$ROOT"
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
