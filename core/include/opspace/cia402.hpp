// The CiA 402 drive profile both ends share (bus/cia402.py is its Python side and test oracle):
// states, statusword and controlword bits, the enable sequence, EMCY codes. Pure functions.
#pragma once

#include <cstdint>
#include <cstring>

namespace opspace::cia402 {

enum State : uint8_t {
  NOT_READY_TO_SWITCH_ON = 0,
  SWITCH_ON_DISABLED = 1,
  READY_TO_SWITCH_ON = 2,
  SWITCHED_ON = 3,
  OPERATION_ENABLED = 4,
  QUICK_STOP_ACTIVE = 5,
  FAULT_REACTION_ACTIVE = 6,
  FAULT = 7,
};

inline const char* name(State s) {
  static const char* names[] = {"NOT_READY_TO_SWITCH_ON", "SWITCH_ON_DISABLED", "READY_TO_SWITCH_ON",
                                "SWITCHED_ON", "OPERATION_ENABLED", "QUICK_STOP_ACTIVE",
                                "FAULT_REACTION_ACTIVE", "FAULT"};
  return names[s <= FAULT ? s : 0];
}

// the state bits (0-3, 5, 6) of each state (CiA 402 table 30)
constexpr uint16_t STATE_BITS[] = {0x0000, 0x0040, 0x0021, 0x0023, 0x0027, 0x0007, 0x000F, 0x0008};
constexpr uint16_t SW_VOLTAGE_ENABLED = 0x0010, SW_REMOTE = 0x0200, SW_TARGET_REACHED = 0x0400,
                   SW_INTERNAL_LIMIT = 0x0800;

constexpr int CW_DISABLE_VOLTAGE = 0x00, CW_QUICK_STOP = 0x02, CW_SHUTDOWN = 0x06, CW_SWITCH_ON = 0x07,
              CW_ENABLE_OPERATION = 0x0F, CW_FAULT_RESET = 0x80;
constexpr int MODE_CST = 10;

// power stage on (torque, a quick stop's braking, or ready for either)
inline bool live(State s) { return s == SWITCHED_ON || s == OPERATION_ENABLED || s == QUICK_STOP_ACTIVE; }

inline int encode_statusword(State s, bool voltage_enabled, bool remote, bool internal_limit, bool target_reached) {
  return STATE_BITS[s] | (voltage_enabled ? SW_VOLTAGE_ENABLED : 0) | (remote ? SW_REMOTE : 0) |
         (internal_limit ? SW_INTERNAL_LIMIT : 0) | (target_reached ? SW_TARGET_REACHED : 0);
}

inline State state_of(int sw) {
  for (State s : {NOT_READY_TO_SWITCH_ON, SWITCH_ON_DISABLED, FAULT_REACTION_ACTIVE, FAULT})
    if ((sw & 0x4F) == STATE_BITS[s]) return s;
  for (State s : {READY_TO_SWITCH_ON, SWITCHED_ON, OPERATION_ENABLED, QUICK_STOP_ACTIVE})
    if ((sw & 0x6F) == STATE_BITS[s]) return s;
  return NOT_READY_TO_SWITCH_ON;  // a pattern of no state: treated as not ready (no torque)
}

enum Command { DISABLE_VOLTAGE, QUICK_STOP, SHUTDOWN, SWITCH_ON, ENABLE_OPERATION, FAULT_RESET_CMD };

// the device-control command in controlword bits 0-3 and 7 (CiA 402 table 28)
inline Command command_of(int cw) {
  if (!(cw & 0x02)) return DISABLE_VOLTAGE;
  if ((cw & 0x06) == 0x02) return QUICK_STOP;
  if ((cw & 0x87) == 0x06) return SHUTDOWN;
  if ((cw & 0x8F) == 0x07) return SWITCH_ON;
  if ((cw & 0x8F) == 0x0F) return ENABLE_OPERATION;
  return FAULT_RESET_CMD;
}

// the controlword that moves a drive one step towards OPERATION ENABLED
inline int next_controlword(State s) {
  switch (s) {
    case SWITCH_ON_DISABLED: return CW_SHUTDOWN;
    case READY_TO_SWITCH_ON:
    case SWITCHED_ON:
    case OPERATION_ENABLED:
    case QUICK_STOP_ACTIVE: return CW_ENABLE_OPERATION;
    case FAULT: return CW_FAULT_RESET;
    default: return CW_DISABLE_VOLTAGE;
  }
}

// EMCY error codes (CiA 301 / 402) and error register bits (0x1001)
constexpr int EMCY_GENERIC = 0x1000, EMCY_COMMUNICATION = 0x8100, EMCY_CAN_OVERRUN = 0x8110,
              EMCY_HEARTBEAT = 0x8130, EMCY_BUS_OFF_RECOVERED = 0x8140, EMCY_PDO_LENGTH = 0x8210,
              EMCY_RPDO_TIMEOUT = 0x8250, EMCY_EXCESS_TORQUE = 0x8311, EMCY_ENCODER = 0x7305,
              EMCY_POSITION_LIMIT = 0x8612;
constexpr int ERR_REG_GENERIC = 0x01, ERR_REG_COMMUNICATION = 0x10, ERR_REG_PROFILE = 0x20;

// this project's manufacturer-specific EMCY byte 0: what tripped (bus/cia402.py FAULT_SOURCE)
enum Source : uint8_t {
  SRC_UNKNOWN = 0, SRC_SYNC = 1, SRC_RPDO = 2, SRC_HEARTBEAT = 3, SRC_TORQUE = 4, SRC_LIMIT = 5,
  SRC_INJECTED = 6, SRC_ENCODER = 7, SRC_PDO_LENGTH = 8, SRC_BUS_OFF = 9, SRC_NMT = 10,
};

inline const char* source_name(Source s) {
  static const char* names[] = {"unknown", "sync", "rpdo", "heartbeat", "torque", "limit", "injected",
                                "encoder", "pdo_length", "bus_off", "nmt"};
  return names[s <= SRC_NMT ? s : 0];
}

// the 5 manufacturer bytes: the source's code and the drive's time in 0.1 ms (u32)
inline void emcy_manufacturer(Source source, double t_s, uint8_t out[5]) {
  double v = t_s * 1e4;
  uint32_t t = 0;
  if (v > 0) t = v >= 4294967295.0 ? 0xFFFFFFFFu : static_cast<uint32_t>(static_cast<int64_t>(v));
  out[0] = source;
  for (int i = 0; i < 4; ++i) out[1 + i] = static_cast<uint8_t>(t >> (8 * i));
}

}  // namespace opspace::cia402
