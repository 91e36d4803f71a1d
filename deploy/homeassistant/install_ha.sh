#!/usr/bin/env bash
# Install one Home Assistant release from PyPI into its own venv, with the requirements of
# the integrations the bldgctl package uses (pinned by the release's package_constraints.txt).
#   deploy/homeassistant/install_ha.sh VERSION PYTHON VENV
# e.g. deploy/homeassistant/install_ha.sh 2024.12.5 python3.12 /tmp/ha-2024.12
set -euo pipefail
version=${1:?Home Assistant version}
python=${2:?python interpreter}
venv=${3:?venv directory}
if [ ! -x "$venv/bin/hass" ]; then
  "$python" -m venv "$venv"
  "$venv/bin/pip" install -q --upgrade pip wheel
  "$venv/bin/pip" install -q "homeassistant==$version"
fi
pkg=$("$venv/bin/python" -c 'import homeassistant, os; print(os.path.dirname(homeassistant.__file__))')
constraints="$pkg/package_constraints.txt"
# The integrations the package and the check's configuration load.
reqs=$("$venv/bin/python" - "$pkg" <<'PY'
import json, sys, pathlib
pkg = pathlib.Path(sys.argv[1])
# frontend: Home Assistant starts in recovery mode without it.
todo = ["rest", "rest_command", "template", "automation", "climate", "generic_thermostat",
        "input_boolean", "input_text", "persistent_notification", "sensor", "switch", "http",
        "logger", "frontend"]
seen, reqs = set(), []
while todo:
    n = todo.pop()
    m = pkg / "components" / n / "manifest.json"
    if n in seen or not m.exists():
        continue
    seen.add(n)
    manifest = json.loads(m.read_text())
    reqs += manifest.get("requirements", [])
    todo += manifest.get("dependencies", []) + manifest.get("after_dependencies", [])
print(" ".join(sorted(set(reqs))))
PY
)
if [ -n "$reqs" ]; then
  # shellcheck disable=SC2086
  "$venv/bin/pip" install -q -c "$constraints" $reqs
fi
"$venv/bin/hass" --version
