"""The bus's DBC is generated from the node layout (bus/dbc.py): the checked-in bus/opspace.dbc
is the six-drive one to the byte, and a seven-drive arm's puts the sensor on node 8."""

from __future__ import annotations

import can
import pytest

from bus import codec, dbc, ids
from tools.busdump import decode_line


def test_the_checked_in_dbc_is_a_fresh_generation():
    assert codec.DBC_PATH.read_text() == dbc.render(6)


@pytest.mark.parametrize("n", [1, 6, 7, 8])
def test_each_layout_has_its_drives_and_the_sensor_after_them(n):
    db = dbc.database(n)
    for j in ids.drive_nodes(n):
        assert db.get_message_by_name(f"DRIVE{j}_TPDO1").frame_id == ids.TPDO1_BASE + j
        assert db.get_message_by_name(f"DRIVE{j}_RPDO1").frame_id == ids.RPDO1_BASE + j
    assert db.get_message_by_name("FTS_TPDO1").frame_id == ids.TPDO1_BASE + ids.ft_node(n)
    assert db.get_message_by_name("FTS_TPDO2").frame_id == ids.TPDO2_BASE + ids.ft_node(n)
    assert len(db.messages) == 3 + 7 * n + 7
    with pytest.raises(KeyError):
        db.get_message_by_name(f"DRIVE{n + 1}_TPDO1")


def test_a_dump_decodes_node_7_as_the_arms_drive_or_its_sensor():
    frame = can.Message(arbitration_id=0x187, data=bytes(8), is_extended_id=False)
    assert "FTS_TPDO1" in decode_line(frame, dbc.database(6))
    frame = can.Message(arbitration_id=0x187, data=bytes(6), is_extended_id=False)
    assert "DRIVE7_TPDO1" in decode_line(frame, dbc.database(7))
    with pytest.raises(ValueError, match="the bus carries 1 to 8"):
        dbc.render(9)
