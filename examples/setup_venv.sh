#!/usr/bin/env bash
# Create (or reuse) the CT-VAM virtual environment and install this checkout into it, editable.
# The venv lives outside the clone ($CTVAM_VENV, default ~/.venvs/ctvam) so clones share it.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${CTVAM_VENV:-$HOME/.venvs/ctvam}"

find_python312() {
    if python3.12 --version >/dev/null 2>&1; then command -v python3.12; return; fi
    local root; root="$(pyenv root 2>/dev/null || echo "$HOME/.pyenv")"
    for py in "$root"/versions/3.12*/bin/python3.12; do [ -x "$py" ] && { echo "$py"; return; }; done
    echo "LeRobot 0.7 needs Python 3.12 or later, and no python3.12 was found." >&2; exit 1
}

if [ ! -x "$VENV/bin/python" ]; then
    echo "Creating $VENV (LeRobot + a CUDA build of torch: about 5.7 GB, a few minutes)"
    "$(find_python312)" -m venv "$VENV"
fi
# (grep only drops the mirror's noise; with pipefail a failing pip still fails the script)
"$VENV/bin/pip" install --quiet --disable-pip-version-check -e ".[test,fetch,bench,openvino]" 2>&1 | { grep -v "^WARNING: Location" || true; }
"$VENV/bin/python" -c "import lerobot_ctvam; print('CT-VAM venv ready:', __import__('sys').prefix)" 2>/dev/null
