"""Rolling-shutter cameras: each row at its own instant (issue 24)."""

from __future__ import annotations

import json

from global_shutter_pin import PIN, live_record, offline_record


def test_global_shutter_positions_are_bit_for_bit_those_before_rolling_shutters(tmp_path):
    pin = json.loads(PIN.read_text())
    assert live_record() == pin["live"]
    assert offline_record(tmp_path) == pin["offline"]
