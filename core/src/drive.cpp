// One emulated CiA 402 joint drive in cyclic synchronous torque mode (pure logic, no I/O).
//
// State machine (CiA 402, controlword bits 0-3 and 7):
//   SWITCH_ON_DISABLED --shutdown--> READY_TO_SWITCH_ON --switch on--> SWITCHED_ON --enable--> OPERATION_ENABLED
//   (0x0F from READY goes straight through), OPERATION_ENABLED --quick stop--> QUICK_STOP_ACTIVE,
//   any --disable voltage--> SWITCH_ON_DISABLED, fault --> FAULT --reset (bit 7 rising)--> SWITCH_ON_DISABLED.
// A controlword that names no transition from the current state is ignored and counted. Torque:
// target (per mille of rated 0x6076) x rated x G, clamped at max torque 0x6072. Encoder:
// floor(q G cpr / 2 pi) increments of the motor-side encoder (G signed).
#include <cmath>

#include "opspace/plant.hpp"

namespace opspace::plant {

using namespace cia402;

double DriveParams::increments_per_rad() const { return gear_ratio * encoder_cpr / (2.0 * M_PI); }

Drive::Drive(const DriveParams& params) : p(params) {
  rated_torque_mNm = p.rated_torque_mNm;
  max_torque_permille = p.max_torque_permille;
}

namespace {

bool voltage_enabled(State s) {
  return s == READY_TO_SWITCH_ON || s == SWITCHED_ON || s == OPERATION_ENABLED || s == QUICK_STOP_ACTIVE;
}

// the command a master keeps sending while it wants to stay in a state (-1: none)
int hold_command(State s) {
  switch (s) {
    case SWITCH_ON_DISABLED: return QUICK_STOP;
    case READY_TO_SWITCH_ON: return SHUTDOWN;
    case SWITCHED_ON: return SWITCH_ON;
    case OPERATION_ENABLED: return ENABLE_OPERATION;
    case QUICK_STOP_ACTIVE: return QUICK_STOP;
    default: return -1;
  }
}

// (state, command) -> next state: the transitions of CiA 402's state machine (-1: none)
int transition(State s, Command c) {
  switch (s) {
    case SWITCH_ON_DISABLED:
      if (c == SHUTDOWN) return READY_TO_SWITCH_ON;  // 2
      break;
    case READY_TO_SWITCH_ON:
      if (c == SWITCH_ON) return SWITCHED_ON;                    // 3
      if (c == ENABLE_OPERATION) return OPERATION_ENABLED;       // 3 + 4
      if (c == DISABLE_VOLTAGE || c == QUICK_STOP) return SWITCH_ON_DISABLED;  // 7
      break;
    case SWITCHED_ON:
      if (c == ENABLE_OPERATION) return OPERATION_ENABLED;  // 4
      if (c == SHUTDOWN) return READY_TO_SWITCH_ON;         // 6
      if (c == DISABLE_VOLTAGE || c == QUICK_STOP) return SWITCH_ON_DISABLED;  // 10
      break;
    case OPERATION_ENABLED:
      if (c == SWITCH_ON) return SWITCHED_ON;            // 5
      if (c == SHUTDOWN) return READY_TO_SWITCH_ON;      // 8
      if (c == DISABLE_VOLTAGE) return SWITCH_ON_DISABLED;  // 9
      if (c == QUICK_STOP) return QUICK_STOP_ACTIVE;     // 11
      break;
    case QUICK_STOP_ACTIVE:
      if (c == DISABLE_VOLTAGE) return SWITCH_ON_DISABLED;  // 12
      if (c == ENABLE_OPERATION) return OPERATION_ENABLED;  // 16 (options 5-8)
      break;
    default: break;
  }
  return -1;
}

}  // namespace

int Drive::statusword() const {
  return encode_statusword(state, voltage_enabled(state), nmt == nmt::OPERATIONAL, saturated,
                           state == OPERATION_ENABLED && mode_display == MODE_CST);
}

bool Drive::brake_engaged() const { return p.has_brake && state != OPERATION_ENABLED && state != QUICK_STOP_ACTIVE; }

double Drive::link_Nm_per_permille() const { return rated_torque_mNm * 1e-6 * p.gear_ratio; }

double Drive::torque_actual_permille() const {
  const double k = link_Nm_per_permille();
  return k != 0.0 ? torque_link_Nm / k : 0.0;
}

void Drive::on_rpdo(int cw, int target) {
  if (nmt != nmt::OPERATIONAL) {
    ++rpdo_while_not_operational;
    return;
  }
  has_pending_cw = has_pending_target = true;
  pending_controlword = cw;
  pending_target = target;
  ++rpdo_since_sync;
}

void Drive::write_controlword(int cw) {
  const int old = controlword;
  controlword = cw;
  const State s = state;
  if (s == FAULT) {
    if ((cw & CW_FAULT_RESET) && !(old & CW_FAULT_RESET)) {  // transition 15 on the rising edge
      state = SWITCH_ON_DISABLED;
      error_code = error_register = 0;
    }
    return;
  }
  const Command command = command_of(cw);
  if (command == hold_command(s) || (command == DISABLE_VOLTAGE && s == SWITCH_ON_DISABLED)) return;
  int next = transition(s, command);
  if (next == OPERATION_ENABLED && s == QUICK_STOP_ACTIVE && p.quick_stop_option != 6) next = -1;
  if (next == QUICK_STOP_ACTIVE && p.quick_stop_option == 0) next = SWITCH_ON_DISABLED;
  if (next < 0) {
    ++ignored_controlwords;
    return;
  }
  state = static_cast<State>(next);
  torque_cmd_link_Nm = 0.0;  // a new state starts from zero torque; OE takes the next target
  if (state == OPERATION_ENABLED) missed_rpdo = 0;
}

bool Drive::set_mode(int m) {
  if (m != 0 && m != MODE_CST) return false;
  mode = mode_display = m;
  return true;
}

void Drive::on_nmt(int s) {
  nmt = s;
  if (s != nmt::OPERATIONAL) has_pending_cw = has_pending_target = false;
}

void Drive::sample(double q_rad, double t_s) {
  const int64_t pos = static_cast<int64_t>(std::floor(q_rad * p.increments_per_rad())) + encoder_offset_inc;
  if (has_last_sample && t_s > last_sample_s)
    velocity_inc_s = static_cast<double>(pos - last_position_inc) / (t_s - last_sample_s);
  has_last_sample = true;
  last_position_inc = pos;
  last_sample_s = t_s;
  position_inc = pos;
}

Drive::Emcy Drive::on_sync(double t_s) {
  // 0x1006 set: the SYNC period the drive expects; one more than half a period late while it
  // runs is a SYNC error (CiA 301's consumer monitoring), as the drive sees the interval
  const bool late = p.cycle_period_s > 0 && has_last_sync && t_s - last_sync_s > 1.5 * p.cycle_period_s;
  has_last_sync = true;
  last_sync_s = t_s;
  if (late && (state == OPERATION_ENABLED || state == QUICK_STOP_ACTIVE))
    return fault(EMCY_COMMUNICATION, ERR_REG_GENERIC | ERR_REG_COMMUNICATION, t_s, SRC_SYNC);
  Emcy emcy;
  if (has_pending_cw) write_controlword(pending_controlword);
  if (has_pending_target) target_permille = pending_target;
  if (state == OPERATION_ENABLED) {
    if (rpdo_since_sync == 0) {
      ++missed_rpdo;
      if (p.rpdo_watchdog_periods > 0 && p.rpdo_watchdog_periods <= missed_rpdo)
        emcy = fault(EMCY_RPDO_TIMEOUT, ERR_REG_GENERIC | ERR_REG_COMMUNICATION, t_s, SRC_RPDO);
    } else {
      missed_rpdo = 0;
    }
    if (!emcy.valid) emcy = update_torque_command(t_s);
  }
  has_pending_cw = has_pending_target = false;
  rpdo_since_sync = 0;
  return emcy;
}

Drive::Emcy Drive::update_torque_command(double t_s) {
  int target = mode_display == MODE_CST ? target_permille : 0;
  const int limit = max_torque_permille;
  saturated = std::abs(target) > limit;
  if (saturated) {
    ++saturated_commands;
    if (p.over_torque_fault) return fault(EMCY_EXCESS_TORQUE, ERR_REG_GENERIC | ERR_REG_PROFILE, t_s, SRC_TORQUE);
    target = target > 0 ? limit : -limit;
  }
  torque_cmd_link_Nm = target * link_Nm_per_permille();
  return Emcy{};
}

Drive::Emcy Drive::check_watchdogs(double t_s, double q_rad) {
  if (state == OPERATION_ENABLED || state == QUICK_STOP_ACTIVE) {
    if (p.sync_timeout_s > 0 && has_last_sync && t_s - last_sync_s > p.sync_timeout_s)
      return fault(EMCY_COMMUNICATION, ERR_REG_GENERIC | ERR_REG_COMMUNICATION, t_s, SRC_SYNC);
    if (p.has_position_limit) {
      const double inc = q_rad * p.increments_per_rad();
      if (!(static_cast<double>(p.limit_lo) <= inc && inc <= static_cast<double>(p.limit_hi)))
        return fault(EMCY_POSITION_LIMIT, ERR_REG_GENERIC | ERR_REG_PROFILE, t_s, SRC_LIMIT);
    }
  }
  if (heartbeat_consumer_ms > 0 && has_master_heartbeat && t_s - last_master_heartbeat_s > heartbeat_consumer_ms * 1e-3) {
    has_master_heartbeat = false;  // report once; monitoring restarts with the next heartbeat
    if (state == OPERATION_ENABLED || state == QUICK_STOP_ACTIVE)
      return fault(EMCY_HEARTBEAT, ERR_REG_GENERIC | ERR_REG_COMMUNICATION, t_s, SRC_HEARTBEAT);
    return Emcy{true, p.node, t_s, EMCY_HEARTBEAT, ERR_REG_COMMUNICATION, SRC_HEARTBEAT};
  }
  return Emcy{};
}

Drive::Emcy Drive::fault(int code, int reg, double t_s, cia402::Source source) {
  state = FAULT;
  torque_cmd_link_Nm = 0.0;
  target_permille = 0;
  error_code = code;
  error_register = reg;
  ++faults;
  return Emcy{true, p.node, t_s, code, reg, source};
}

void Drive::quick_stop_done(double qd_rad_s) {
  if (state == QUICK_STOP_ACTIVE && p.quick_stop_option == 2 && std::abs(qd_rad_s) < 1e-3) state = SWITCH_ON_DISABLED;
}

}  // namespace opspace::plant
