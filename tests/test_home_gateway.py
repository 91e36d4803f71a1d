"""The gateway contract's documents: docs/gateway.md and the Home Assistant package keep
the fail-safe schedule and apply it once valid_until has passed."""

from __future__ import annotations

import json
from pathlib import Path

import yaml

from tests.helpers.homeassistant import ha

ROOT = Path(__file__).resolve().parents[1]


def test_home_assistant_package_follows_the_fail_safe_contract() -> None:
    pkg = ha("bldgctl.yaml")
    (sensor,) = pkg["rest"][0]["sensor"]
    assert {"fallback_schedule", "valid_until"} <= set(sensor["json_attributes"])
    kept = pkg["template"][0]
    assert "fallback_schedule" in yaml.safe_dump(kept)
    automations = {a["id"]: a for a in pkg["automation"]}
    safe = yaml.safe_dump(automations["bldgctl_fail_safe"])
    assert "sensor.bldgctl_fail_safe_schedule" in safe and "climate.set_temperature" in safe


def test_gateway_document_names_every_part_of_the_contract() -> None:
    text = (ROOT / "docs" / "gateway.md").read_text(encoding="utf-8")
    for words in ("every 60 s", "valid_until", "fallback_schedule", "heartbeat",
                  "backup_allowed", "minimum **run and off times**"):  # fmt: skip
        assert words in text.replace("\n", " ").replace("Minimum", "minimum"), words


def _dump(node: object) -> str:
    return json.dumps(node, ensure_ascii=False)


def test_home_assistant_package_loads_before_and_after_2025_5() -> None:
    # Trigger-based template entities take `triggers:`/`conditions:` only from 2025.5 on;
    # `trigger:`/`condition:` load on every version the README names (2024.10+).
    for block in ha("bldgctl.yaml")["template"]:
        assert "triggers" not in block and "conditions" not in block
    kept = ha("bldgctl.yaml")["template"][0]
    assert {"trigger", "condition", "sensor"} <= set(kept)
    # Filled at start-up, not only when the schedule changes afterwards.
    assert {"platform": "homeassistant", "event": "start"} in kept["trigger"]


def test_home_assistant_package_heats_only_and_switches_mode_first() -> None:
    automations = {a["id"]: a for a in ha("bldgctl.yaml")["automation"]}
    for name in ("bldgctl_apply_action", "bldgctl_fail_safe"):
        text = _dump(automations[name]["actions"])
        # Only a climate entity in heat or off is touched: never one that is cooling.
        assert "states('climate.heat_pump') in ['heat', 'off']" in text, name
        # set_hvac_mode heat comes before set_temperature (generic_thermostat ignores an
        # hvac_mode inside set_temperature); set_temperature carries none.
        assert text.index('"hvac_mode": "heat"') < text.index("climate.set_temperature"), name
        tail = text[text.index("climate.set_temperature") :]
        assert "hvac_mode" not in tail, name
        # backup_allowed switches the backup heater's enable switch, where there is one.
        assert "switch.backup_heater" in text and "has_value('switch.backup_heater')" in text
    # Off only from heat.
    apply = _dump(automations["bldgctl_apply_action"]["actions"])
    at = apply.index('"hvac_mode": "off"')
    off = apply[at - 400 : at]
    assert "states('climate.heat_pump') == 'heat'" in off


def test_home_assistant_fail_safe_waits_a_grace_period() -> None:
    automations = {a["id"]: a for a in ha("bldgctl.yaml")["automation"]}
    safe = automations["bldgctl_fail_safe"]
    assert safe["variables"]["grace_s"] >= 120
    (cond,) = safe["conditions"]
    assert "until + timedelta(seconds=grace_s)" in cond["value_template"]
    # The schedule's °C setpoints go to a °F system converted.
    assert "c * 1.8 + 32" in _dump(safe["actions"])


def test_home_assistant_package_exposes_the_plan_entities() -> None:
    names = {s["unique_id"] for block in ha("bldgctl.yaml")["template"] for s in block["sensor"]}
    assert {"bldgctl_predicted_indoor", "bldgctl_plan", "bldgctl_source", "bldgctl_reason",
            "bldgctl_fail_safe_schedule"} <= names  # fmt: skip
    savings = ha("bldgctl.yaml")["rest"][1]["sensor"][0]
    assert savings["unique_id"] == "bldgctl_savings_month"


def test_home_assistant_examples_use_https() -> None:
    secrets = ha("secrets.example.yaml")
    urls = [v for k, v in secrets.items() if k.endswith(("_url", "_url_template"))]
    assert urls and all(u.startswith("https://") for u in urls)
    readme = (ROOT / "deploy" / "homeassistant" / "README.md").read_text(encoding="utf-8")
    assert "heating only" in readme.lower() and "2024.12.5" in readme and "°F" in readme


def test_home_assistant_stale_answer_is_the_fail_safes() -> None:
    # Past valid_until plus the grace period, the apply automation does nothing, so it and
    # the fail-safe never apply different setpoints (or backup states) in turn.
    automations = {a["id"]: a for a in ha("bldgctl.yaml")["automation"]}
    grace = automations["bldgctl_fail_safe"]["variables"]["grace_s"]
    conditions = _dump(automations["bldgctl_apply_action"]["conditions"])
    assert f"now() < until + timedelta(seconds={grace})" in conditions
