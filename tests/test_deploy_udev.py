"""deploy/99-plantfuse.rules grants the group the devices the drivers open."""

from __future__ import annotations

import re
from pathlib import Path

from drivers.discovery import RELAY_IDS
from drivers.usb_relay import PRODUCT_ID, VENDOR_ID

RULES = Path(__file__).resolve().parents[1] / "deploy" / "99-plantfuse.rules"


def rules() -> list[dict[str, str]]:
    out = []
    for line in RULES.read_text().splitlines():
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        out.append(dict(re.findall(r'(\w+(?:\{\w+\})?)[=+]?=+"([^"]*)"', line)))
    return out


def test_every_rule_is_group_plantfuse_0660():
    rs = rules()
    assert rs
    for r in rs:
        assert r["GROUP"] == "plantfuse" and r["MODE"] == "0660", r
        assert re.fullmatch(r"[0-9a-f]{4}", r["ATTRS{idVendor}"]), r


def test_relay_board_ids_match_the_driver():
    got = {
        (int(r["ATTRS{idVendor}"], 16), int(r["ATTRS{idProduct}"], 16))
        for r in rules()
        if "ATTRS{idProduct}" in r and r["SUBSYSTEM"] in ("usb", "hidraw")
    }
    assert (VENDOR_ID, PRODUCT_ID) in got
    assert set(RELAY_IDS) <= got
