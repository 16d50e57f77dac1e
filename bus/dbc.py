"""The bus's DBC for an arm of n drives, generated: drive j on node j + 1, the F/T sensor on the
node after the last drive (bus/ids.py). ``bus/opspace.dbc`` is ``render(6)``, checked in so that
cantools and other tools read a real file (tests/test_dbc.py keeps the two equal); an arm with
another number of joints gets its own from :func:`database`.

    python -m bus.dbc 7 > my_arm.dbc
"""

from __future__ import annotations

import functools
import sys

import cantools

from bus import ids

_NMT_STATES = '0 "BOOTUP" 4 "STOPPED" 5 "OPERATIONAL" 127 "PRE_OPERATIONAL"'
_EMCY_CODES = ('4096 "generic error" 29445 "encoder" 33024 "communication" 33040 "CAN overrun" 33072 "heartbeat lost" '
               '33088 "recovered from bus off" 33296 "PDO length" 33360 "RPDO timeout" 33553 "excess torque" '
               '34322 "position limit"')
_COUNT = {1: "one", 2: "two", 3: "three", 4: "four", 5: "five", 6: "six", 7: "seven", 8: "eight"}


def _emcy(node: int, name: str) -> str:
    return (f"BO_ {ids.EMCY_BASE + node} {name}_EMCY: 8 {name}\n"
            f' SG_ {name}_ErrorCode : 0|16@1+ (1,0) [0|65535] "" MASTER\n'
            f' SG_ {name}_ErrorRegister : 16|8@1+ (1,0) [0|255] "" MASTER\n'
            f' SG_ {name}_ManufacturerError : 24|40@1+ (1,0) [0|1099511627775] "" MASTER\n')


def _sdo_and_heartbeat(node: int, name: str) -> str:
    return (f"BO_ {ids.Function.SDO_TX + node} {name}_SDO_TX: 8 {name}\n"
            f' SG_ {name}_SdoTxCommand : 0|8@1+ (1,0) [0|255] "" MASTER\n'
            f' SG_ {name}_SdoTxIndex : 8|16@1+ (1,0) [0|65535] "" MASTER\n'
            f' SG_ {name}_SdoTxSubindex : 24|8@1+ (1,0) [0|255] "" MASTER\n'
            f' SG_ {name}_SdoTxData : 32|32@1+ (1,0) [0|4294967295] "" MASTER\n\n'
            f"BO_ {ids.Function.SDO_RX + node} {name}_SDO_RX: 8 MASTER\n"
            f' SG_ {name}_SdoRxCommand : 0|8@1+ (1,0) [0|255] "" {name}\n'
            f' SG_ {name}_SdoRxIndex : 8|16@1+ (1,0) [0|65535] "" {name}\n'
            f' SG_ {name}_SdoRxSubindex : 24|8@1+ (1,0) [0|255] "" {name}\n'
            f' SG_ {name}_SdoRxData : 32|32@1+ (1,0) [0|4294967295] "" {name}\n\n'
            f"BO_ {ids.HEARTBEAT_BASE + node} {name}_HEARTBEAT: 1 {name}\n"
            f' SG_ {name}_NmtState : 0|8@1+ (1,0) [0|127] "" MASTER\n')


def _drive(node: int) -> str:
    d = f"DRIVE{node}"
    return (_emcy(node, d) + "\n"
            f"BO_ {ids.TPDO1_BASE + node} {d}_TPDO1: 6 {d}\n"
            f' SG_ {d}_Statusword : 0|16@1+ (1,0) [0|65535] "" MASTER\n'
            f' SG_ {d}_PositionActual : 16|32@1- (1,0) [-2147483648|2147483647] "inc" MASTER\n\n'
            f"BO_ {ids.RPDO1_BASE + node} {d}_RPDO1: 4 MASTER\n"
            f' SG_ {d}_Controlword : 0|16@1+ (1,0) [0|65535] "" {d}\n'
            f' SG_ {d}_TargetTorque : 16|16@1- (1,0) [-32768|32767] "permille" {d}\n\n'
            f"BO_ {ids.TPDO2_BASE + node} {d}_TPDO2: 6 {d}\n"
            f' SG_ {d}_VelocityActual : 0|32@1- (1,0) [-2147483648|2147483647] "inc/s" MASTER\n'
            f' SG_ {d}_TorqueActual : 32|16@1- (1,0) [-32768|32767] "permille" MASTER\n\n'
            + _sdo_and_heartbeat(node, d) + "\n")


def _sensor(node: int) -> str:
    return (_emcy(node, "FTS") + "\n"
            f"BO_ {ids.TPDO1_BASE + node} FTS_TPDO1: 8 FTS\n"
            ' SG_ FTS_Fx : 0|16@1- (0.02,0) [-655.36|655.34] "N" MASTER\n'
            ' SG_ FTS_Tx : 16|16@1- (0.001,0) [-32.768|32.767] "Nm" MASTER\n'
            ' SG_ FTS_Fy : 32|16@1- (0.02,0) [-655.36|655.34] "N" MASTER\n'
            ' SG_ FTS_Ty : 48|16@1- (0.001,0) [-32.768|32.767] "Nm" MASTER\n\n'
            f"BO_ {ids.RPDO1_BASE + node} FTS_RPDO1: 1 MASTER\n"
            ' SG_ FTS_Command : 0|8@1+ (1,0) [0|255] "" FTS\n\n'
            f"BO_ {ids.TPDO2_BASE + node} FTS_TPDO2: 8 FTS\n"
            ' SG_ FTS_Fz : 0|16@1- (0.02,0) [-655.36|655.34] "N" MASTER\n'
            ' SG_ FTS_Tz : 16|16@1- (0.001,0) [-32.768|32.767] "Nm" MASTER\n'
            ' SG_ FTS_Status : 32|16@1+ (1,0) [0|65535] "" MASTER\n'
            ' SG_ FTS_Sample : 48|16@1+ (1,0) [0|65535] "" MASTER\n\n'
            + _sdo_and_heartbeat(node, "FTS") + "\n")


def render(n_drives: int) -> str:
    """The DBC text of the bus of an arm of ``n_drives`` joints (1 to 8)."""
    if not 1 <= n_drives <= ids.MAX_DRIVES:
        raise ValueError(f"{n_drives} drives; the bus carries 1 to {ids.MAX_DRIVES}")
    drives = ids.drive_nodes(n_drives)
    ft = ids.ft_node(n_drives)
    nodes = [f"DRIVE{j}" for j in drives] + ["FTS"]
    all_nodes = ",".join(nodes)
    span = f"node {drives[0]}" if n_drives == 1 else f"nodes {drives[0]}-{drives[-1]}"
    out = ('VERSION "opspace-hil 1"\n\nNS_ :\n\tCM_\n\tVAL_\n\tBA_DEF_\n\tBA_\n\nBS_:\n\n'
           f"BU_: MASTER {' '.join(nodes)}\n\n"
           "BO_ 0 NMT: 2 MASTER\n"
           f' SG_ NMT_Command : 0|8@1+ (1,0) [0|255] "" {all_nodes}\n'
           f' SG_ NMT_Node : 8|8@1+ (1,0) [0|127] "" {all_nodes}\n\n'
           f"BO_ {ids.SYNC_ID} SYNC: 0 MASTER\n\n"
           f"BO_ {ids.HEARTBEAT_BASE + ids.MASTER_NODE} MASTER_HEARTBEAT: 1 MASTER\n"
           f' SG_ MASTER_NmtState : 0|8@1+ (1,0) [0|127] "" {all_nodes}\n\n')
    out += "".join(_drive(j) for j in drives) + _sensor(ft)
    drives_word = _COUNT[n_drives] + (" CiA 402 drive" if n_drives == 1 else " CiA 402 drives")
    out += (f'CM_ "opspace-hil CAN bus: {drives_word} ({span}, cyclic synchronous torque, mode 10), a wrist F/T '
            f'sensor (node {ft}) and the servo-level master (heartbeat node {ids.MASTER_NODE}). Little endian '
            'throughout.";\n'
            f'CM_ BO_ {ids.SYNC_ID} "SYNC: produced by the master at the servo rate; drives sample encoders on it and '
            'apply the torque received in the previous period.";\n'
            f'CM_ BO_ {ids.TPDO1_BASE + ft} "F/T sample, first frame (ATI short layout: Fx, Tx, Fy, Ty). 16-bit '
            'counts: 50 counts/N, 1000 counts/Nm (0x2110/0x2111). Sent on SYNC or on request.";\n'
            f'CM_ BO_ {ids.TPDO2_BASE + ft} "F/T sample, second frame (Fz, Tz, status, sample counter). Status bit 0: '
            'saturated, bit 1: biased, bit 15: fault.";\n'
            f'CM_ BO_ {ids.RPDO1_BASE + ft} "F/T command: 0x02 request one sample, 0x04 bias (tare at the current '
            'load), 0x05 clear bias.";\n')
    for j in drives:
        out += (f'CM_ SG_ {ids.RPDO1_BASE + j} DRIVE{j}_TargetTorque "Target torque 0x6071, per mille of motor rated '
                'torque 0x6076; applied at the next SYNC.";\n'
                f'CM_ SG_ {ids.TPDO1_BASE + j} DRIVE{j}_PositionActual "Position actual value 0x6064 in motor encoder '
                'increments, sampled at SYNC.";\n')
    out += ('\nVAL_ 0 NMT_Command 1 "START" 2 "STOP" 128 "ENTER_PRE_OPERATIONAL" 129 "RESET_NODE" '
            '130 "RESET_COMMUNICATION" ;\n'
            f"VAL_ {ids.HEARTBEAT_BASE + ids.MASTER_NODE} MASTER_NmtState {_NMT_STATES} ;\n")
    out += "".join(f"VAL_ {ids.HEARTBEAT_BASE + j} DRIVE{j}_NmtState {_NMT_STATES} ;\n" for j in drives)
    out += (f"VAL_ {ids.HEARTBEAT_BASE + ft} FTS_NmtState {_NMT_STATES} ;\n"
            f'VAL_ {ids.RPDO1_BASE + ft} FTS_Command 2 "REQUEST_SAMPLE" 4 "BIAS" 5 "CLEAR_BIAS" ;\n')
    out += "".join(f"VAL_ {ids.EMCY_BASE + j} DRIVE{j}_ErrorCode {_EMCY_CODES} ;\n" for j in drives)
    out += f"VAL_ {ids.EMCY_BASE + ft} FTS_ErrorCode {_EMCY_CODES} ;\n"
    return out


@functools.cache
def database(n_drives: int) -> cantools.database.Database:
    """The bus definition of an arm of ``n_drives`` joints, as cantools reads it."""
    return cantools.database.load_string(render(n_drives), database_format="dbc", strict=True)


if __name__ == "__main__":
    sys.stdout.write(render(int(sys.argv[1]) if len(sys.argv) > 1 else 6))
