#!/usr/bin/env bash
# Run the socketcan-marked tests inside the VM (real vcan0); exit code is pytest's, 125 = no VM.
#
#   tests/vm/vcan-pytest.sh [pytest args...]       e.g. -v --junitxml=out/vcan-junit.xml
#
# PYTHON (default: the checkout's .venv/bin/python) runs pytest; its bin directory goes first on
# PATH in the guest, so the project's console scripts (diagd, virtual-ecu, cantools) are found.
# VCAN_TESTS (default tests/test_socketcan.py) limits collection: importing every test module
# under emulation would cost more than running the socketcan tests.
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
cd "$here/../.."

python=${PYTHON:-.venv/bin/python}
python=$(cd "$(dirname "$python")" && pwd)/$(basename "$python")
[ -x "$python" ] || { echo "vcan-pytest: no python at $python (set PYTHON)" >&2; exit 125; }

# -o addopts='': the project's default addopts deselect socketcan. -p no:cacheprovider: the
# guest's view of the checkout is writable, but a cache written from the VM helps nobody.
cmd="export PATH=$(printf %q "$(dirname "$python")"):\$PATH"
cmd+="; exec $(printf %q "$python") -m pytest -m socketcan -o addopts='' -p no:cacheprovider"
cmd+=" $(printf '%q ' ${VCAN_TESTS:-tests/test_socketcan.py} "$@")"
exec "$here/run-in-vm.sh" "$cmd"
