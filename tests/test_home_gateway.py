"""The gateway contract's documents: docs/gateway.md and the Home Assistant package keep
the fail-safe schedule and apply it once valid_until has passed."""

from __future__ import annotations

from pathlib import Path

import yaml

from tests.helpers.homeassistant import ha

ROOT = Path(__file__).resolve().parents[1]


def test_home_assistant_package_follows_the_fail_safe_contract() -> None:
    pkg = ha("bldgctl.yaml")
    (sensor,) = pkg["rest"][0]["sensor"]
    assert {"fallback_schedule", "valid_until"} <= set(sensor["json_attributes"])
    (kept,) = pkg["template"]
    assert "fallback_schedule" in yaml.safe_dump(kept)
    automations = {a["id"]: a for a in pkg["automation"]}
    safe = yaml.safe_dump(automations["bldgctl_fail_safe"])
    assert "sensor.bldgctl_fail_safe_schedule" in safe and "climate.set_temperature" in safe


def test_gateway_document_names_every_part_of_the_contract() -> None:
    text = (ROOT / "docs" / "gateway.md").read_text(encoding="utf-8")
    for words in ("every 60 s", "valid_until", "fallback_schedule", "heartbeat",
                  "backup_allowed", "minimum **run and off times**"):  # fmt: skip
        assert words in text.replace("\n", " ").replace("Minimum", "minimum"), words
