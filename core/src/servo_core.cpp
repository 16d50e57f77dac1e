// The servo's cycle (servo.hpp): the schedule of one cycle, the modes and the rules between
// them, the tasks and the law per mode, the safety rules and the records.
#include <algorithm>
#include <cmath>
#include <cstdio>
#include <stdexcept>

#include "opspace/io.hpp"
#include "opspace/plant.hpp"
#include "opspace/servo.hpp"

namespace opspace::servo {

using namespace cia402;

namespace {

constexpr double START_COEFFICIENT_TOLERANCE_RAD = 0.01;  // the first coefficients must be evaluated this close
constexpr double ENCODER_JUMP_MARGIN_RAD = 0.002;  // quantization and a sample taken for its neighbour SYNC
constexpr double LOCKSTEP_FT_GRACE_S = 0.2;
// modes (tests/oracles/servo/modes.py is their Python statement)
constexpr int FAULT_RESET_CYCLES = 10;
constexpr int SHUTDOWN_ACK_CYCLES = 20;
constexpr double FAULT_QUICK_STOP_S = 0.3;
constexpr double STILL_RAD_S = 0.02;
constexpr int STOP_MIN_CYCLES = 5;
constexpr double BRAKING_RAD_S = 0.05;
enum Phase { DRAIN, ESTIMATE, LAW, AHEAD, SYNC, SEND, OVERLAPPED, COLLECT };

std::string quoted(const std::string& s) {
  std::string out = "\"";
  for (char c : s) {
    if (c == '"' || c == '\\') {
      out += '\\';
      out += c;
    } else if (c == '\n') {
      out += "\\n";
    } else {
      out += c;
    }
  }
  return out + "\"";
}

std::string state_names(const std::vector<State>& states) {
  std::string out = "[";
  for (size_t i = 0; i < states.size(); ++i) out += (i ? ", '" : "'") + std::string(name(states[i])) + "'";
  return out + "]";
}

std::string nmt_name(int state) {
  switch (state) {
    case nmt::BOOTUP: return "BOOTUP";
    case nmt::STOPPED: return "STOPPED";
    case nmt::OPERATIONAL: return "OPERATIONAL";
    case nmt::PRE_OPERATIONAL: return "PRE_OPERATIONAL";
    default: {
      char buf[48];
      std::snprintf(buf, sizeof buf, "state 0x%02X (not CiA 301's)", state);
      return buf;
    }
  }
}

int64_t floor_div(int64_t a, int64_t b) {
  int64_t q = a / b;
  if ((a % b != 0) && ((a < 0) != (b < 0))) --q;
  return q;
}

// the encoder-jump rule (tests/oracles/servo/watch.py): farther from the prediction than any real
// motion takes a joint over its interval
bool encoder_jump(const VecN& error, const VecN& over_s, double vmax, double margin, bool late, std::string& why) {
  const int n = static_cast<int>(error.size());
  const VecN worst = error.cwiseAbs();
  const double shortest = over_s.minCoeff();
  if (worst.maxCoeff() <= 2.0 * vmax * shortest + margin) return false;
  int j = 0;
  double best = -1e300;
  VecN limit(n);
  for (int i = 0; i < n; ++i) {
    limit[i] = 2.0 * vmax * over_s[i] + margin;
    if (worst[i] - limit[i] > best) {
      best = worst[i] - limit[i];
      j = i;
    }
  }
  if (worst[j] <= limit[j]) return false;
  char buf[256];
  std::snprintf(buf, sizeof buf,
                "joint %d: its %ssample is %+.4f rad from the prediction after %.1f ms, beyond the %.4f rad that %g "
                "rad/s allows (an encoder jump?)",
                j + 1, late ? "late " : "", error[j], 1e3 * over_s[j], limit[j], vmax);
  why = buf;
  return true;
}

}  // namespace

const char* mode_name(Mode m) {
  static const char* names[] = {"WAIT_COEFFS", "ENABLING", "SETTLING", "RUNNING", "SAFE_HOLD", "STOPPING", "DONE", "FAULT"};
  return names[static_cast<int>(m)];
}

std::string py_repr(double v) {
  if (std::isnan(v)) return "nan";
  if (std::isinf(v)) return v > 0 ? "inf" : "-inf";
  return plant::json_number(v);
}

ServoCore::ServoCore(const ServoParams& p, FrameBus* bus, ServoLink* link)
    : p_(p), link_(link), n_(p.n) {
  master_.init(bus, p.fd, p.drives, p.host_clock_timestamps, p.use_drive_velocity, p.ft_every_sync);
  fb_.init(n_);
  observer_ = JointObserver(n_, p.period_s, p.velocity_filter_hz);
  op_.second_order = p.second_order;
  tau_ = tau_hist0_ = tau_hist1_ = VecN::Zero(n_);
  cw_ = IntN::Constant(n_, CW_SHUTDOWN);
  feedback_missing_ = IntN::Zero(n_);
  rejected_in_row_ = IntN::Zero(n_);
  q_ = qd_ = VecN::Zero(n_);
  qd_products(qd_, qq_, q2_);
  wrench_S_ = Vec6::Constant(std::nan(""));
  unsampled_ = late_taken_ = BoolN::Constant(n_, false);
  driven_ = BoolN::Constant(n_, false);
  states_.assign(n_, state_of(0));
  inc_per_rad_.resize(n_);
  nm_per_permille_.resize(n_);
  torque_limit_.resize(n_);
  for (int j = 0; j < n_; ++j) {
    inc_per_rad_[j] = p.drives[j].inc_per_rad;
    nm_per_permille_[j] = p.drives[j].Nm_per_permille;
    torque_limit_[j] = p.drives[j].torque_limit_Nm;
    heartbeat_ms_[p.drives[j].node] = p.drives[j].heartbeat_ms;
  }
  dt_ = law_dt_ = p.period_s;
  loss_fault_cycles_ = std::max<int64_t>(1, static_cast<int64_t>(std::ceil(p.feedback_loss_fault_s / p.period_s - 1e-9)));
  pipelined_ = p.pipelined;
  lead_s = pipelined_ && !p.lockstep ? p.pipelined_lead_fraction * p.period_s : 0.0;
  const Gains& g = p.gains;
  force_gains_ = ForceGains{g.kpf, g.kif, p.force_integral_limit_N, p.contact_loss_s, g.kpm, g.kim,
                            p.moment_integral_limit_Nm, g.kam, p.max_align_speed_rad_s, g.kac, p.max_comply_speed_m_s};
  phase_window.assign(static_cast<size_t>(kWindow) * (kPhases + 1), 0.0);
}

const char* ServoCore::counter_name(int c) {
  static const char* names[] = {"cycles", "deadline_misses", "feedback_incomplete", "late_feedback_frames", "torque_saturated", "stale_feedback_torque", "safe_hold_cycles", "coefficients_used", "skipped_cycles", "same_cycle_after_gap", "contacts_made", "contacts_lost", "ft_stale_cycles", "other_node_emcy", "rejected_samples", "rejected_wrenches"};
  return names[c];
}

// --- phases -------------------------------------------------------------------------------------

void ServoCore::phases_start() {
  std::fill(std::begin(phase_now_), std::end(phase_now_), 0.0);
  cpu_start_ = thread_cpu_s();
  t_mark_ = monotonic_s();
}

void ServoCore::mark(int phase) {
  const double now = monotonic_s();
  phase_now_[phase] += now - t_mark_;
  t_mark_ = now;
}

void ServoCore::phases_end(int64_t cycle) {
  const double cpu = last_cpu_s = thread_cpu_s() - cpu_start_;
  const size_t row = static_cast<size_t>(phase_cycles % kWindow) * (kPhases + 1);
  double total = 0.0;
  for (int i = 0; i < kPhases; ++i) {
    phase_window[row + i] = phase_now_[i];
    total += phase_now_[i];
  }
  phase_window[row + kPhases] = cpu;
  ++phase_cycles;
  if (slowest.size() < 10 || total > slowest.back().total) {
    Slow s{total, cycle, {}, cpu};
    std::copy(std::begin(phase_now_), std::end(phase_now_), s.phases);
    slowest.push_back(s);
    std::stable_sort(slowest.begin(), slowest.end(), [](const Slow& a, const Slow& b) { return a.total > b.total; });
    if (slowest.size() > 10) slowest.resize(10);
  }
}

// --- events and faults --------------------------------------------------------------------------

void ServoCore::event(const std::string& type, const std::string& fields_json) {
  const double t_s = p_.lockstep ? static_cast<double>(k) * p_.period_s : monotonic_s() - t0;
  link_->event(type, k, t_s, "{" + fields_json + "}");
}

void ServoCore::fault(const std::string& why) {
  if (mode == Mode::FAULT) return;
  mode = Mode::FAULT;
  fault_cycles = 0;
  ok = false;
  faults.emplace_back(k, why);
  event("fault", "\"reason\": " + quoted(why));
}

bool ServoCore::drives_safe() const {
  for (State s : drive_states_)
    if (live(s)) return false;
  return true;
}

bool ServoCore::acting() const {
  return mode == Mode::RUNNING || mode == Mode::SETTLING || mode == Mode::SAFE_HOLD || mode == Mode::ENABLING;
}

double ServoCore::since(double t_last, double t) const {
  return p_.lockstep || std::isnan(t_last) ? p_.period_s : t - t_last;
}

// --- one cycle ----------------------------------------------------------------------------------

Mode ServoCore::step(double t_sched, double woke) {
  Master& master = master_;
  ++k;
  const int64_t kk = k;
  phases_start();
  fb_.reset();
  late_taken_.setConstant(false);
  master.drain(fb_);  // what came after the last cycle's deadline: its late frames, EMCY, heartbeats
  mark(DRAIN);
  const double T = p_.period_s;
  const double t_due = p_.lockstep ? t_sched : std::max(t_sched, monotonic_s());
  const double gap = since(last_sync_, t_due);
  const bool pipelined = pipelined_ && predict_across(gap, T);
  const bool has_deadline = !p_.lockstep;
  // pipelined: this SYNC's answer is wanted by the next cycle's law, so the wait for it ends as
  // that cycle starts (lead_s before the next SYNC); same-cycle computes on it, so it waits long
  const double deadline = pipelined ? t_sched + T - lead_s : t_sched + p_.feedback_timeout_fraction * T;
  if (pipelined_ && !pipelined) ++counter(C_SAME_CYCLE_AFTER_GAP);
  double t_sync = 0, t_sent = 0, t_cmd = 0;
  if (pipelined) {
    if (has_pending_record_) {  // from a same-cycle cycle before this one
      record(pending_timing_, pending_cycle_);
      has_pending_record_ = false;
    }
    VecN late_q;
    BoolN late = BoolN::Constant(n_, false);
    const bool has_late = take_late(late_q, late);
    observer_.correct_late(has_late ? &late_q : nullptr, has_late ? &late : nullptr);
    check_encoders(false);  // before the law runs on them
    VecN x, v;
    observer_.predict(has_next_accel_ ? &next_accel_ : nullptr, gap, x, v);
    set_state(x, v);
    law_dt_ = since(last_law_t_, t_due);
    last_law_t_ = t_due;
    // stale: a drive's sample of the last SYNC neither on time nor among the late frames
    bool stale = false;
    for (int j = 0; j < n_; ++j) stale = stale || (unsampled_[j] && !late[j]);
    if (counter(C_CYCLES) && stale && acting()) ++counter(C_STALE_FEEDBACK_TORQUE);
    mark(ESTIMATE);
    act(kk);
    stage();
    sleep_until(t_sched);
    // frames of the last SYNC that came during the law; a bus that stamps frames on this host's
    // clock has collect tell them by their stamps instead
    if (!master.host_clock_timestamps) master.drain(fb_);
    t_cmd = monotonic_s();
    sync(true, t_sync);  // SYNC and RPDOs at once
    t_sent = t_sync;
    written();
    mark(OVERLAPPED);
    const bool complete = has_deadline && master.host_clock_timestamps ? collect_at(deadline) : collect(has_deadline, deadline);
    VecN lq;
    BoolN lv = BoolN::Constant(n_, false);
    const bool hl = take_late(lq, lv);
    sense(complete, hl ? &lq : nullptr, hl ? &lv : &lv, true);
    mark(ESTIMATE);
  } else {
    sleep_until(t_sched);
    sync(false, t_sync);
    overlapped();  // the last cycle's records while the drives answer
    mark(OVERLAPPED);
    const bool complete = collect(has_deadline, deadline);
    VecN lq;
    BoolN lv = BoolN::Constant(n_, false);
    const bool hl = take_late(lq, lv);
    sense(complete, hl ? &lq : nullptr, hl ? &lv : &lv, false);
    if (!complete && acting()) ++counter(C_STALE_FEEDBACK_TORQUE);
    mark(ESTIMATE);
    law_dt_ = dt_;
    last_law_t_ = t_sync;
    act(kk);
    stage();
    t_cmd = monotonic_s();
    master.send_commands();
    t_sent = monotonic_s();
    written();
  }
  for (int j = 0; j < n_; ++j) unsampled_[j] = !fb_.got_position[j];  // for the next pipelined stale count
  if (kk % p_.params_every == 0 && !p_.lockstep) publish_joint_state(t_sync);
  has_next_accel_ = model_acceleration_now(next_accel_);  // for the observer's next prediction
  const double ahead = phase_now_[AHEAD];
  phases_end(kk);
  const int64_t hb_every = std::max<int64_t>(1, static_cast<int64_t>(std::nearbyint(p_.heartbeat_period_ms * 1e-3 / T)));
  if (kk % hb_every == 0) master.send_heartbeat();
  ++counter(C_CYCLES);
  const bool missed = !p_.lockstep && t_sent > t_sched + T;  // the commands were not out before the next SYNC
  counter(C_DEADLINE_MISSES) += missed ? 1 : 0;
  const double compute = p_.lockstep ? t_sent - t_sync : t_sent - woke - ahead;
  // carried to record(): the SYNC time in period_s and the command time in command_latency_s
  TimingRecord r{};
  r.cycle = kk;
  r.scheduled_s = t_sched - lead_s;
  r.woke_s = woke;
  r.period_s = t_sync;  // carried: the SYNC time, turned into the period in record()
  r.compute_s = compute;
  r.cpu_s = last_cpu_s;
  r.feedback_latency_s = fb_.last_frame_s;
  r.command_latency_s = t_cmd;
  r.coeff_age_s = coefficient_age_s();
  r.missed = missed;
  if (pipelined) {
    record(r, kk);
  } else {
    pending_timing_ = r;
    pending_cycle_ = kk;
    has_pending_record_ = true;
  }
  return mode;
}

void ServoCore::finish() {
  t_end = monotonic_s();
  if (has_pending_record_) {
    record(pending_timing_, pending_cycle_);
    has_pending_record_ = false;
  }
}

bool ServoCore::collect(bool has_deadline, double deadline) {
  // lockstep waits for the sensor's sample of the SYNC too (not after a cycle whose sample
  // never came: a silent sensor must not cost every cycle the grace)
  const bool grace = p_.lockstep && ft_silent_cycles_ == 0;
  // lockstep without the emulator's notes: a drive silent last cycle is not waited for again
  // (with them, what was sent is waited for, and only that)
  bool any_missing = false;
  BoolN expect(n_);
  for (int j = 0; j < n_; ++j) {
    expect[j] = feedback_missing_[j] == 0;
    any_missing = any_missing || feedback_missing_[j] != 0;
  }
  link_->before_blocking();
  const bool skip_silent = p_.lockstep && any_missing && !master_.has_notes();
  const bool complete = master_.collect(fb_, has_deadline, deadline, p_.lockstep_stall_timeout_s, grace,
                                        LOCKSTEP_FT_GRACE_S, p_.lockstep, skip_silent ? &expect : nullptr);
  mark(COLLECT);
  return complete;
}

bool ServoCore::collect_at(double deadline) {
  link_->before_blocking();
  const bool complete = master_.collect_at(fb_, deadline, deadline_woke_s);
  mark(COLLECT);
  return complete;
}

void ServoCore::sleep_until(double t_sync_due) {
  if (!p_.lockstep) {
    const double wait = t_sync_due - monotonic_s();
    if (wait > 0.0) {
      link_->before_blocking();
      opspace::sleep_until(t_sync_due);
    }
    mark(AHEAD);
  }
}

void ServoCore::sync(bool with_commands, double& t_sync) {
  t_sync = master_.send_sync(with_commands);
  dt_ = since(last_sync_, t_sync);
  last_sync_ = t_sync;
  mark(SYNC);
}

void ServoCore::check_encoders(bool on_time) {
  const auto late = std::move(observer_.late_errors);
  observer_.late_errors.clear();
  if (mode == Mode::FAULT || mode == Mode::DONE || !observer_.initialised) return;
  std::string why;
  bool found = on_time && encoder_jump(observer_.error_rad, observer_.error_over_s, p_.max_joint_speed_rad_s,
                                        ENCODER_JUMP_MARGIN_RAD, false, why);
  if (found && p_.glitch_fault_samples > 1)
    why += " - " + std::to_string(p_.glitch_fault_samples) + " such samples in a row";
  for (const auto& e : late) {
    if (found) break;
    found = encoder_jump(e.error, e.over, p_.max_joint_speed_rad_s, ENCODER_JUMP_MARGIN_RAD, true, why);
  }
  if (found) fault(why);
}

bool ServoCore::take_late(VecN& late_q, BoolN& late) {
  late = BoolN::Constant(n_, false);
  if (!fb_.late_frames) return false;
  bool any = false;
  int heard_count = 0;
  for (int j = 0; j < n_; ++j) {
    late[j] = fb_.got_late[j] && !late_taken_[j];
    any = any || late[j];
    heard_count += late[j] ? 1 : 0;
  }
  if (!any) return false;
  for (int j = 0; j < n_; ++j) late_taken_[j] = late_taken_[j] || late[j];
  counter(C_LATE_FEEDBACK_FRAMES) += heard_count;
  for (int j = 0; j < n_; ++j)
    if (!(fb_.got_position[j] || !late[j])) fb_.statusword[j] = fb_.late_statusword[j];
  late_q = fb_.late_position_inc.cwiseQuotient(inc_per_rad_);
  return true;
}

void ServoCore::set_state(const VecN& q, const VecN& qd) {
  q_ = q;
  qd_ = qd;
  qd_products(qd_, qq_, q2_);
  has_pose_ = false;  // the estimated pose of this cycle, computed once when first needed
  has_ori_err_ = false;
}

std::string ServoCore::describe_emcy(int code, int reg, const uint8_t m[5]) const {
  auto it = p_.emcy_names.find(code);
  char buf[160];
  std::snprintf(buf, sizeof buf, "0x%04X %s", code, it != p_.emcy_names.end() ? it->second.c_str() : "unknown code");
  std::string out = buf;
  if (m[0] >= 1 && m[0] <= 10) out += std::string(" (source: ") + source_name(static_cast<Source>(m[0])) + ")";
  std::snprintf(buf, sizeof buf, ", register 0x%02X", reg);
  return out + buf;
}

// A sample farther from the observer's prediction than any real motion takes the joint over the
// time it was predicted (the encoder-jump rule) is discarded before the observer sees it, and
// counted as lost: a master discards one implausible frame (a glitch, a corrupted payload) and
// predicts across it; glitch_fault_samples of a joint in a row is the fault, naming the joint.
// Returns whether one was discarded.
bool ServoCore::screen_samples(const VecN& q_meas) {
  if (!observer_.initialised || p_.glitch_fault_samples <= 1) return false;  // 1: the first one faults
  VecN x_pred, v_pred;
  observer_.predict(has_next_accel_ ? &next_accel_ : nullptr, dt_, x_pred, v_pred);
  bool any = false;
  for (int j = 0; j < n_; ++j) {
    if (!fb_.got_position[j]) continue;
    const double over_s = observer_.since_s[j] + dt_;
    const double error = q_meas[j] - x_pred[j];
    const double limit = 2.0 * p_.max_joint_speed_rad_s * over_s + ENCODER_JUMP_MARGIN_RAD;
    if (std::abs(error) <= limit) {
      rejected_in_row_[j] = 0;
      continue;
    }
    if (++rejected_in_row_[j] >= p_.glitch_fault_samples) continue;  // the jump rule faults on it, below
    fb_.got_position[j] = false;
    ++counter(C_REJECTED_SAMPLES);
    any = true;
  }
  return any;
}

void ServoCore::sense(bool complete, const VecN* late_q, const BoolN* late, bool for_next_cycle) {
  if (p_.lockstep && !complete && !fb_.answer_closed)  // closed: a lost frame, the rules below
    fault("lockstep: feedback did not arrive within the stall timeout");
  const VecN q_meas = fb_.position_inc.cwiseQuotient(inc_per_rad_);
  if (screen_samples(q_meas)) complete = false;
  if (!complete) ++counter(C_FEEDBACK_INCOMPLETE);
  for (int j = 0; j < n_; ++j) feedback_missing_[j] = (fb_.got_position[j] || fb_.got_late[j]) ? 0 : feedback_missing_[j] + 1;
  if (mode != Mode::FAULT && mode != Mode::DONE) {
    int j = 0;
    for (int i = 1; i < n_; ++i)
      if (feedback_missing_[i] > feedback_missing_[j]) j = i;
    if (feedback_missing_[j] >= loss_fault_cycles_)
      fault("feedback lost from drive " + std::to_string(j + 1) + " for " + std::to_string(feedback_missing_[j]) + " cycles");
  }
  VecN q, qd_obs;
  observer_.update(q_meas, fb_.got_position, has_next_accel_ ? &next_accel_ : nullptr, dt_, late_q,
                   late_q ? late : nullptr, q, qd_obs);
  check_encoders(true);
  const VecN qd = (p_.use_drive_velocity && fb_.got_velocity.all()) ? VecN(fb_.velocity_inc_s.cwiseQuotient(inc_per_rad_))
                                                                   : qd_obs;
  if (for_next_cycle) {
    q_ = q;  // recorded and published; the next law predicts on from the observer
    qd_ = qd;
  } else {
    set_state(q, qd);
  }
  // a new whole sample of the sensor, for this cycle's law and records (a discarded one stays
  // discarded: the sample held is the last one taken)
  bool take_wrench = fb_.has_wrench && fb_.wrench_seq != frames_seq_;
  if (take_wrench) {
    if (wrench_plausible(fb_.wrench_a, fb_.wrench_b)) {
      ft_rejected_in_row_ = 0;
    } else if (++ft_rejected_in_row_ < p_.glitch_fault_samples) {
      // flagged saturated or faulty, or beyond the sensor's range: a glitch until it repeats,
      // discarded and counted as a lost sample (the last one held)
      ++counter(C_REJECTED_WRENCHES);
      fb_.got_wrench = false;
      frames_seq_ = fb_.wrench_seq;
      take_wrench = false;
    } else if (!(fb_.wrench_b[2] & (ft::STATUS_SATURATED | ft::STATUS_FAULT)) && mode != Mode::FAULT &&
               mode != Mode::DONE) {  // flagged: the force task's rule names it
      fault("the F/T sensor's sample is beyond its range (servo.ft_range_N " + py_repr(p_.ft_range_N) +
            " N, ft_range_Nm " + py_repr(p_.ft_range_Nm) + " N m) - " + std::to_string(ft_rejected_in_row_) +
            " such samples in a row");
    }
  }
  if (take_wrench) {
    has_frames_ = true;
    std::copy(fb_.wrench_a, fb_.wrench_a + 4, frames_a_);
    std::copy(fb_.wrench_b, fb_.wrench_b + 4, frames_b_);
    frames_seq_ = fb_.wrench_seq;
  }
  ft_silent_cycles_ = fb_.got_wrench ? 0 : ft_silent_cycles_ + 1;
  if (!fb_.emcy.empty()) {
    if (mode != Mode::FAULT && mode != Mode::DONE) {
      for (const auto& e : fb_.emcy)
        if (e.code != 0 && e.node <= n_) {
          fault("EMCY from drive " + std::to_string(e.node) + ": " + describe_emcy(e.code, e.reg, e.manufacturer));
          break;
        }
    }
    for (const auto& e : fb_.emcy) {  // the other nodes' (the F/T sensor's): counted, the first of each said
      if (e.code == 0 || e.node <= n_) continue;
      ++counter(C_OTHER_NODE_EMCY);
      const std::pair<int, int> key{e.node, e.code};
      if (std::find(emcy_said_.begin(), emcy_said_.end(), key) == emcy_said_.end()) {
        emcy_said_.push_back(key);
        event("other_node_emcy", "\"node\": " + std::to_string(e.node) +
                                     ", \"what\": " + quoted(describe_emcy(e.code, e.reg, e.manufacturer)));
      }
    }
  }
  // the drives' heartbeats, consumed while they are enabled; their silence judged every params period
  if (mode == Mode::SETTLING || mode == Mode::RUNNING || mode == Mode::SAFE_HOLD) {
    std::string why;
    for (const auto& [node, state] : fb_.heartbeats)
      if (node <= n_ && state != nmt::OPERATIONAL) {
        why = "drive " + std::to_string(node) + ": its heartbeat reports NMT " + nmt_name(state);
        break;
      }
    if (why.empty() && k % p_.params_every == 0 && p_.drive_heartbeat_timeout_periods > 0) {
      for (const auto& [node, ms] : heartbeat_ms_) {
        auto seen = master_.heartbeat_seen.find(node);
        if (ms <= 0 || seen == master_.heartbeat_seen.end()) continue;
        const double silent_s = static_cast<double>(master_.cycle - seen->second) * p_.period_s;
        if (silent_s > p_.drive_heartbeat_timeout_periods * ms * 1e-3) {
          char buf[128];
          std::snprintf(buf, sizeof buf, "drive %d: no heartbeat for %.0f ms (its producer time %d ms)", node,
                        silent_s * 1e3, ms);
          why = buf;
          break;
        }
      }
    }
    if (!why.empty()) fault(why);
  }
  bool changed = static_cast<int>(statusword_key_.size()) != n_;
  for (int j = 0; !changed && j < n_; ++j) changed = statusword_key_[j] != fb_.statusword[j];
  if (changed) {  // decoded only when a statusword changed
    statusword_key_.assign(fb_.statusword.data(), fb_.statusword.data() + n_);
    for (int j = 0; j < n_; ++j) {
      states_[j] = state_of(static_cast<int>(fb_.statusword[j]));
      driven_[j] = states_[j] == OPERATION_ENABLED;
    }
  }
  if (mode != Mode::FAULT && mode != Mode::DONE && mode != Mode::WAIT_COEFFS && mode != Mode::ENABLING) {
    for (int j = 0; j < n_; ++j)
      if (states_[j] == FAULT) {
        fault("drive " + std::to_string(j + 1) + " reports FAULT");
        break;
      }
  }
}

void ServoCore::act(int64_t kk) {
  // coefficients (lockstep: the parameter level must see this cycle's q before we wait)
  if (kk % p_.params_every == 0 && p_.lockstep) publish_joint_state(static_cast<double>(kk) * p_.period_s);
  select_coefficients();
  handle_tasks();
  const bool was_fault = mode == Mode::FAULT;
  try {
    update();
  } catch (const std::exception& e) {  // never a crash
    fault(std::string("control law failed: ") + e.what());
  }
  if (mode != Mode::FAULT && !tau_.allFinite()) fault("non-finite torque from the control law");
  if (mode == Mode::FAULT && !was_fault) fault_outputs();  // the cycle that detects a fault sends the quick stop
  mark(LAW);
}

void ServoCore::stage() {
  VecN permille(n_);
  for (int j = 0; j < n_; ++j) {
    const double v = nm_per_permille_[j] != 0 ? tau_[j] / nm_per_permille_[j] : 0.0;
    permille[j] = std::isfinite(v) ? v : 0.0;
  }
  master_.stage_commands(cw_, permille);
}

void ServoCore::written() {
  mark(SEND);
  const bool torque_mode = mode == Mode::ENABLING || mode == Mode::SETTLING || mode == Mode::RUNNING ||
                           mode == Mode::SAFE_HOLD || mode == Mode::STOPPING;
  tau_hist0_ = tau_hist1_;
  tau_hist1_ = torque_mode && cw_[0] == CW_ENABLE_OPERATION ? tau_ : VecN::Zero(n_);
}

void ServoCore::publish_joint_state(double t_s) {
  if (!observer_.initialised) return;  // never a partial first sample
  JointState js;
  js.seq = floor_div(k, p_.params_every);
  js.cycle = k;
  js.t_s = t_s;
  js.q = q_;
  js.qd = qd_;
  js.tau = tau_;
  js.payload_seq = payload_seq_;
  js.payload_kg = payload_.mass_kg;
  js.payload_com_T = payload_com_T_;
  link_->publish_joint_state(js);
}

void ServoCore::overlapped() {
  if (has_pending_record_) {
    record(pending_timing_, pending_cycle_);
    has_pending_record_ = false;
  }
}

bool ServoCore::model_acceleration_now(VecN& out) {
  // over the coming period: the model, this cycle's velocity and the command sent in the
  // previous cycle (CST applies a command at the SYNC after it was sent)
  if (!coeffs_ || !p_.observer_model_acceleration) return false;
  out = model_acceleration(*coeffs_, tau_hist0_, qd_, p_.friction.torque(qd_), driven_);
  return true;
}

bool ServoCore::wrench_plausible(const int a[4], const int b[4]) const {
  if (b[2] & (ft::STATUS_SATURATED | ft::STATUS_FAULT)) return false;
  const double kf = 1.0 / ft::COUNTS_PER_N, kt = 1.0 / ft::COUNTS_PER_NM;
  const double f = std::max({std::abs(a[0] * kf), std::abs(a[2] * kf), std::abs(b[0] * kf)});
  const double t = std::max({std::abs(a[1] * kt), std::abs(a[3] * kt), std::abs(b[1] * kt)});
  return f <= p_.ft_range_N && t <= p_.ft_range_Nm;
}

void ServoCore::decode_wrench() {
  if (!has_frames_ || frames_seq_ == decoded_seq_) return;
  decoded_seq_ = frames_seq_;
  const int* a = frames_a_;  // Fx, Tx, Fy, Ty
  const int* b = frames_b_;  // Fz, Tz, status, sample
  ft_status_ = b[2];
  const double kf = 1.0 / ft::COUNTS_PER_N, kt = 1.0 / ft::COUNTS_PER_NM;
  wrench_S_ << a[0] * kf, a[2] * kf, b[0] * kf, a[1] * kt, a[3] * kt, b[1] * kt;
}

// --- coefficients -------------------------------------------------------------------------------

void ServoCore::select_coefficients() {
  if (p_.lockstep) {
    const int64_t need = p_.params_every * floor_div(k - p_.coefficient_delay, p_.params_every);
    if (need <= 0) return;
    if (need != coeff_cycle_) {
      std::shared_ptr<const Coefficients> c;
      if (!link_->wait_coefficients(need, p_.lockstep_stall_timeout_s, c)) {
        fault("lockstep: coefficients of cycle " + std::to_string(need) + " did not arrive");
        return;
      }
      use(c, need, static_cast<double>(need) * p_.period_s);
    }
    return;
  }
  double t_eval;
  std::shared_ptr<const Coefficients> c;
  if (link_->latest_coefficients(coeff_t_, t_eval, c)) {
    use(c, -1, t_eval);
    used_latency_s.push_back(monotonic_s() - t_eval);
  }
}

void ServoCore::use(std::shared_ptr<const Coefficients> c, int64_t cycle, double t_eval) {
  coeff_cycle_ = cycle;
  coeff_t_ = t_eval;
  coeffs_ = std::move(c);
  op_.set(coeffs_.get());
  terms_.form(*coeffs_);
  ++counter(C_COEFFICIENTS_USED);
}

void ServoCore::estimated_pose(Vec3& p, Mat3& R) {
  if (!has_pose_) {
    op_.pose(q_, pose_p_, pose_R_);
    has_pose_ = true;
  }
  p = pose_p_;
  R = pose_R_;
}

double ServoCore::coefficient_age_s() const {
  if (!coeffs_) return std::nan("");
  if (p_.lockstep) return static_cast<double>(k - coeff_cycle_) * p_.period_s;
  return monotonic_s() - coeff_t_;
}

// --- tasks --------------------------------------------------------------------------------------

void ServoCore::handle_tasks() {
  // live tasks: one at a time; planned from the sequence as it is now (lockstep: at once, here)
  for (;;) {
    if (live_in_flight_) {
      LiveJob job;
      if (!link_->take_live(p_.lockstep, job)) return;
      live_in_flight_ = false;
      join_live(job);
      if (!p_.lockstep) return;
    }
    if (!link_->live_waiting()) return;
    LiveSnapshot snap;
    snap.mode = mode;
    snap.q = q_;
    snap.n_segments = static_cast<int>(seq_.segments.size());
    snap.index = seq_.index;
    snap.pending = seq_.live_start(snap.last, snap.p0, snap.R0);
    link_->live_poll(snap);
    live_in_flight_ = true;
  }
}

void ServoCore::join_live(const LiveJob& job) {
  std::string error = job.error;
  if (error.empty() && (mode == Mode::STOPPING || mode == Mode::FAULT || mode == Mode::DONE))
    error = std::string("the servo is ") + mode_name(mode) + ", not accepting tasks";
  if (error.empty() && !job.has_segment) error = "no segment planned";
  std::string reply = "\"id\": " + job.reply_id_json;
  if (!error.empty()) {
    rejections.push_back(error);
    reply += ", \"accepted\": false, \"message\": " + quoted(error);
  } else {
    if (static_cast<int>(seq_.segments.size()) >= p_.max_segments) {
      rejections.push_back("too many segments queued");
      event("task_reply", reply + ", \"accepted\": false, \"message\": \"too many segments queued\"");
      return;
    }
    Segment seg = job.segment;
    seg.uid = next_uid_++;
    seq_.add(seg, job.replace);
    char buf[64];
    std::snprintf(buf, sizeof buf, "), %.2f s", seg.duration);
    reply += ", \"accepted\": true, \"message\": " +
             quoted("queued as segment " + std::to_string(seg.index) + " (" + seg.name + buf);
  }
  event("task_reply", reply);
}

// --- the law, per mode --------------------------------------------------------------------------

void ServoCore::update() {
  const ServoParams& cfg = p_;
  Mode m = mode;
  const bool stoppable = m == Mode::WAIT_COEFFS || m == Mode::ENABLING || m == Mode::SETTLING || m == Mode::RUNNING ||
                         m == Mode::SAFE_HOLD;
  if (stop_requested.load() && stoppable) {
    enter_stopping();
    m = mode;
  }
  if (m == Mode::WAIT_COEFFS) {
    cw_.setConstant(CW_SHUTDOWN);
    tau_.setZero();
    if (stop_requested.load()) {
      mode = Mode::DONE;
    } else if (!coeffs_ && !cfg.lockstep && monotonic_s() - t0 > cfg.start_timeout_s) {
      char buf[64];
      std::snprintf(buf, sizeof buf, "no coefficients %g s after the start: ", cfg.start_timeout_s);
      fault(std::string(buf) + (observer_.initialised
                                    ? "the joint state is published; is the parameter level running, on the same zenoh?"
                                    : "no whole feedback sample from the drives yet, so no joint state was published"));
    } else if (coeffs_ && observer_.initialised && !planner_requested_ &&
               (q_ - coeffs_->q).cwiseAbs().maxCoeff() < START_COEFFICIENT_TOLERANCE_RAD) {
      // plan from coefficients evaluated where the arm is; in real time never inside a cycle
      // (the planner answers later), in lockstep at once (the cycle count must not depend on the host)
      Vec3 p;
      Mat3 R;
      estimated_pose(p, R);
      hold_ref_ = still(p, R);
      has_hold_ref_ = true;
      planner_requested_ = true;
      link_->request_plan(p, R, q_);
      if (cfg.lockstep) planner_done_ = take_plan(true);
    } else if (planner_requested_) {
      if (!planner_done_) planner_done_ = take_plan(false);
      if (planner_done_) {
        if (!rejections.empty()) {
          fault("scenario rejected: " + rejections.front());
        } else {
          mode = Mode::ENABLING;
          enable_cycles_ = 0;
          fault_resets_.clear();
          event("enabling");
        }
      }
    }
    return;
  }
  if (m == Mode::FAULT || m == Mode::DONE) {
    fault_outputs();
    return;
  }
  const double speed = qd_.cwiseAbs().maxCoeff();
  if (!std::isfinite(speed) || !q_.allFinite()) {
    fault("non-finite joint state");
    return;
  }
  if (speed > cfg.max_joint_speed_rad_s) {
    int j = 0;
    for (int i = 1; i < n_; ++i)
      if (std::abs(qd_[i]) > std::abs(qd_[j])) j = i;
    char buf[160];
    std::snprintf(buf, sizeof buf, "joint %d velocity estimate %.2f rad/s beyond the plausible %s rad/s", j + 1, qd_[j],
                  py_repr(cfg.max_joint_speed_rad_s).c_str());
    fault(buf);
    return;
  }
  if (!cfg.lockstep && (m == Mode::RUNNING || m == Mode::SETTLING || m == Mode::SAFE_HOLD) &&
      coefficient_age_s() > cfg.coefficient_max_age_s) {
    if (m != Mode::SAFE_HOLD) {
      safe_from_ = m;
      hold_q_ = q_;
      has_hold_q_ = true;
      mode = m = Mode::SAFE_HOLD;
      event("safe_hold", "\"coefficient_age_s\": " + plant::json_number(coefficient_age_s()));
    }
  } else if (m == Mode::SAFE_HOLD) {
    mode = m = safe_from_;
    event("resume", "\"coefficient_age_s\": " + plant::json_number(coefficient_age_s()));
    if (force_) force_->ramp_from_measured();  // the joint hold let the force drift: ramp back from it
  }
  if (m == Mode::ENABLING) {
    ++enable_cycles_;
    // CiA 402's sequence; a drive found in FAULT gets one fault reset; still in FAULT after
    // FAULT_RESET_CYCLES, or not all enabled within the timeout: a fault
    std::vector<int> resets;
    std::string why;
    for (int j = 0; j < n_ && why.empty(); ++j) {
      if (states_[j] != FAULT) continue;
      auto it = fault_resets_.find(j);
      if (it == fault_resets_.end()) {
        fault_resets_[j] = enable_cycles_;
        resets.push_back(j);
      } else if (enable_cycles_ - it->second > FAULT_RESET_CYCLES) {
        why = "drive " + std::to_string(j + 1) + " stays in FAULT after a fault reset";
      }
    }
    if (why.empty() && enable_cycles_ * cfg.period_s > cfg.enable_timeout_s)
      why = "drives not OPERATION_ENABLED within " + py_repr(cfg.enable_timeout_s) + " s: " + state_names(states_);
    for (int j : resets) event("fault_reset", "\"drive\": " + std::to_string(j + 1));
    if (!why.empty()) {
      fault(why);
      return;
    }
    bool enabled = true;
    for (int j = 0; j < n_; ++j) {
      cw_[j] = next_controlword(states_[j]);
      enabled = enabled && states_[j] == OPERATION_ENABLED;
    }
    tau_ = opspace(hold_ref_, 6, cfg.gains, nullptr, nullptr);
    if (enabled) {
      mode = Mode::SETTLING;
      settle_ = 0;
      event("enabled");
    }
    return;
  }
  cw_.setConstant(CW_ENABLE_OPERATION);
  if (m == Mode::SAFE_HOLD) {
    ++counter(C_SAFE_HOLD_CYCLES);
    const VecN e = hold_q_ - q_;
    tau_ = coeffs_->A * (cfg.safe_hold_kp * e - cfg.safe_hold_kv * qd_) + coeffs_->g;
  } else if (m == Mode::SETTLING) {
    tau_ = opspace(hold_ref_, 6, cfg.gains, nullptr, nullptr);
    if (++settle_ >= cfg.settle_cycles) {
      mode = Mode::RUNNING;
      seq_.restart();
      segment_started();
    }
  } else if (m == Mode::RUNNING) {
    tau_ = running();
  } else if (m == Mode::STOPPING) {
    ++stop_cycles_;
    if (shutdown_cycles_ == 0) {
      tau_ = opspace(hold_ref_, 6, cfg.gains, nullptr, nullptr);
      // hold until the arm is still (after a few cycles), or for at most stop_timeout_s
      const bool still_ = qd_.cwiseAbs().maxCoeff() < STILL_RAD_S;
      const bool hold_on = !((still_ && stop_cycles_ > STOP_MIN_CYCLES) || stop_cycles_ * cfg.period_s > cfg.stop_timeout_s);
      if (!hold_on) shutdown_cycles_ = 1;
    }
    if (shutdown_cycles_) {
      // one way: once shut down, never re-enable
      cw_.setConstant(CW_SHUTDOWN);  // torque off, brakes on
      tau_.setZero();
      bool done = true;
      for (State s : states_) done = done && (s == READY_TO_SWITCH_ON || s == SWITCH_ON_DISABLED);
      if (done) {
        mode = Mode::DONE;
        event("stopped");
      } else if (shutdown_cycles_ > SHUTDOWN_ACK_CYCLES) {
        fault("drives did not acknowledge the shutdown within " + std::to_string(SHUTDOWN_ACK_CYCLES) +
              " cycles: " + state_names(states_));
      }
      ++shutdown_cycles_;
    }
  }
  saturated_ = saturate(tau_, torque_limit_);
  if (saturated_) ++counter(C_TORQUE_SATURATED);
}

bool ServoCore::take_plan(bool wait) {
  bool rejected;
  std::string message;
  std::vector<Segment> segs;
  if (!link_->take_plan(wait, rejected, message, segs)) return false;
  for (auto& seg : segs) seg.uid = next_uid_++;
  seq_.reset(&hold_ref_, rejected ? std::vector<Segment>{} : std::move(segs));
  if (rejected) {
    rejections.push_back(message);
    event("task_rejected", "\"message\": " + quoted(message));
  }
  return true;
}

void ServoCore::segment_started() {
  if (!seq_.current()) return;
  Segment& seg = seq_.segments[seq_.index];
  event("segment_start", "\"segment\": " + std::to_string(seq_.index) + ", \"name\": " + quoted(seg.name) +
                             ", \"kind\": " + quoted(kind_name(seg.kind)) +
                             ", \"duration_s\": " + plant::json_number(seg.duration));
  if (seg.joint_space() || seg.joint_pd) seq_.absolute();
  if (seg.kind == Segment::JOINT_GOTO) {
    // from where the arm is (the plan's q0 is its estimate of that): never a step in q
    seg.q0 = q_;
    const double T = seg.duration - seg.settle_s;
    const double peak = (seg.q1 - seg.q0).cwiseAbs().maxCoeff() * 1.875 / T;
    if (peak > 3.0) {
      char buf[96];
      std::snprintf(buf, sizeof buf, "peak joint speed %.2f rad/s exceeds 3.0 rad/s; make duration_s longer", peak);
      fault("task " + std::to_string(seg.index) + " (" + seg.name + ") from the arm's configuration: " + buf);
    }
  }
}

VecN ServoCore::running() {
  const ServoParams& cfg = p_;
  while (const Segment* expired = seq_.expired()) {
    const Segment seg = *expired;
    event("segment_end", "\"segment\": " + std::to_string(seq_.index) + ", \"name\": " + quoted(seg.name));
    const Segment* nxt = seq_.following();
    if (seg.has_force && force_ && force_->phase == APPROACH && (!nxt || !nxt->has_force || nxt->slides())) {
      // only another press may go on approaching: a slide needs the surface
      fault("force task " + seg.name + " ended without contact" +
            (nxt && nxt->slides() ? "; " + nxt->name + " slides along a surface it has not found" : ""));
      return VecN::Zero(n_);
    }
    if (seg.kind == Segment::IDENTIFY_PAYLOAD && !identified(seg)) return VecN::Zero(n_);
    if (seg.has_force) {  // the frame the tool's contact leaves for what follows
      Vec3 p;
      Mat3 R;
      estimated_pose(p, R);
      if (seg.force.align && (!nxt || !nxt->has_force || !nxt->force.align)) seq_.keep_alignment(seg, R);
      if (!nxt || !nxt->has_force) {
        seq_.leave_force(seg, p);
        force_.reset();
        force_uid_ = -1;
        has_force_cmd_ = false;
      }
    }
    seq_.advance();
    segment_started();
  }
  const Segment* cur = seq_.current();
  if (!cur) {
    if (cfg.has_scenario && !stop_requested.load()) stop_requested = true;  // the scenario is done
    return opspace(seq_.final_ref, 6, cfg.gains, nullptr, nullptr);
  }
  const Segment& seg = *cur;
  const double t = seq_.tick(law_dt_);  // the task clock follows the states the law runs on
  Gains gains = cfg.gains;
  if (seg.has_kvq) gains.kvq = seg.kvq;
  // the null-space acceleration: the task's Gamma_0 (eq. 24) and the redundancy demo's kick
  VecN a0;
  const bool has_kick = seg.has_perturb && t < 0.1;
  const bool has_a0 = has_kick || seg.null_space.active;
  if (has_a0) {
    a0 = seg.null_space.active ? seg.null_space.acceleration(q_, coeffs_->grad_log_w6) : VecN(VecN::Zero(n_));
    if (has_kick) a0 += seg.perturb_qd / 0.1;  // a joint acceleration for 0.1 s
  }
  if (seg.joint_space() || seg.joint_pd) {
    VecN q_d, qd_d, qdd_d;
    seg.joint_reference(t, q_d, qd_d, qdd_d);
    if (seg.joint_space()) {  // the pose of the joint reference (the estimator's, at q_d)
      Vec3 p_d;
      Mat3 R_d;
      op_.pose_of(q_d, p_d, R_d);
      ref_now_ = still(p_d, R_d);
    } else {  // the baseline tracks the Cartesian task's reference
      ref_now_ = seg.reference(t);
    }
    has_ref_now_ = true;
    VecN tau = seg.joint_pd ? joint_pd_gravity(coeffs_->g, q_, qd_, q_d, qd_d, cfg.joint_pd_kp, cfg.joint_pd_kd)
                            : joint_computed_torque(*coeffs_, q_, qd_, q_d, qd_d, qdd_d, gains);
    return tau + friction_ff(qd_d);
  }
  const Reference ref = seq_.shifted(seg.reference(t));
  if (seg.has_force) return force_law(seg, ref, gains, has_a0 ? &a0 : nullptr);
  if (seg.kind == Segment::IDENTIFY_PAYLOAD) identify(seg, t);
  return opspace(ref, seg.m, gains, has_a0 ? &a0 : nullptr, nullptr);
}

VecN ServoCore::friction_ff(const VecN& qd_desired) const {
  if (p_.friction_mode == 0) return VecN::Zero(n_);
  return p_.friction.torque(p_.friction_mode == 1 ? qd_desired : qd_);
}

VecN ServoCore::force_law(const Segment& seg, const Reference& ref, const Gains& gains, const VecN* null_accel) {
  const ServoParams& cfg = p_;
  // the force-controlled direction from the wrist sensor's last sample, motion across it
  if (!force_) {
    force_ = std::make_unique<ForceControl>(seg.force, force_gains_);
    force_uid_ = seg.uid;
  } else if (force_uid_ != seg.uid) {
    force_->retarget(seg.force);  // planning made sure it is along the same direction
    force_uid_ = seg.uid;
  }
  if (ft_silent_cycles_) ++counter(C_FT_STALE_CYCLES);  // the last sample held (and counted)
  decode_wrench();
  if (ft_silent_cycles_ * cfg.period_s > cfg.ft_silence_fault_s || !wrench_S_.allFinite()) {
    fault("force task: no F/T sample for " + std::to_string(ft_silent_cycles_) +
          " cycles (more than servo.ft_silence_fault_s = " + py_repr(cfg.ft_silence_fault_s) + " s)");
    return VecN::Zero(n_);
  }
  if (ft_status_ & (ft::STATUS_SATURATED | ft::STATUS_FAULT)) {
    char buf[96];
    std::snprintf(buf, sizeof buf, "force task: the F/T sensor reports status 0x%04X (saturated or faulty)", ft_status_);
    fault(buf);
    return VecN::Zero(n_);
  }
  Vec3 p;
  Mat3 R;
  estimated_pose(p, R);
  const int made = force_->contacts_made, lost = force_->contacts_lost;
  const Mat3 R_WS = R * cfg.R_TS;
  const Vec6 w_S = contact_wrench_S(R_WS);
  Vec3 moment;
  if (seg.force.align) moment = applied_moment_W(w_S, R_WS, R * cfg.p_TS);
  const ForceCommand cmd = force_->step(applied_force_W(w_S, R_WS), p, law_dt_, seg.force.align ? &moment : nullptr);
  if (force_->no_contact) {
    fault("force task " + seg.name + ": no contact within approach_limit_m = " + py_repr(seg.force.approach_limit_m) + " m");
    return VecN::Zero(n_);
  }
  if (force_->contacts_made != made) {
    ++counter(C_CONTACTS_MADE);
    char buf[64];
    std::snprintf(buf, sizeof buf, "%.3f", force_->f_contact);
    event("contact", "\"segment\": " + std::to_string(seq_.index) + ", \"force_N\": " + plant::json_number(std::strtod(buf, nullptr)));
  }
  if (force_->contacts_lost != lost) {
    ++counter(C_CONTACTS_LOST);
    event("contact_lost", "\"segment\": " + std::to_string(seq_.index));
  }
  if (seg.force.complies() && force_->engaged) {
    const Vec3 d = p - ref.p;
    const Vec3 n = seg.force.n;
    const double across = seg.force.comply ? (d - d.dot(n) * n).norm() : std::abs(d.dot(seg.force.free_axis));
    if (across > cfg.max_comply_m) {
      char buf[200];
      std::snprintf(buf, sizeof buf,
                    ": complying moved the tool %.1f mm across the force from its reference (more than "
                    "servo.max_comply_m = %.1f mm)",
                    1e3 * across, 1e3 * cfg.max_comply_m);
      fault("force task " + seg.name + buf);
      return VecN::Zero(n_);
    }
    seq_.complied();
  }
  if (seg.force.align) {
    const double turned = log_so3(R * ref.R.transpose()).norm() * 180.0 / M_PI;
    if (turned > cfg.max_align_angle_deg) {
      char buf[160];
      std::snprintf(buf, sizeof buf, ": aligning turned the tool %.1f deg from its reference orientation (more than ",
                    turned);
      fault("force task " + seg.name + buf + "servo.max_align_angle_deg = " + py_repr(cfg.max_align_angle_deg) + ")");
      return VecN::Zero(n_);
    }
  }
  force_cmd_ = cmd;
  has_force_cmd_ = true;
  return opspace(ref, seg.m, gains, null_accel, &cmd);
}

void ServoCore::integral_term(const Vec3& e_p, int m, const Gains& gains, bool force_task, Vec6& f_m) {
  // F_m* - ki integral(e): what the model leaves out (an unknown load, friction the model has
  // wrong), integrated in motion tasks while running and held through force tasks (their Omega
  // keeps it out of the force-controlled directions), clamped so that |ki integral| stays under
  // the limit per axis
  if (mode == Mode::RUNNING && !force_task) {
    if (gains.ki_pos > 0) {
      const double lim = p_.integral_limit_m_s2 / gains.ki_pos;
      integral_p_ = (integral_p_ + e_p * law_dt_).cwiseMax(-lim).cwiseMin(lim);
    }
    if (gains.ki_ori > 0 && m == 6) {
      const double lim = p_.integral_limit_rad_s2 / gains.ki_ori;
      integral_r_ = (integral_r_ + ori_err_ * law_dt_).cwiseMax(-lim).cwiseMin(lim);
    }
  }
  f_m.head<3>() -= gains.ki_pos * integral_p_;
  if (m == 6) f_m.tail<3>() -= gains.ki_ori * integral_r_;
}

void ServoCore::identify(const Segment& seg, double t) {
  if (identify_uid_ != seg.uid) {
    payload_est_.reset();
    identify_uid_ = seg.uid;
  }
  int pose;
  double u;
  bool measuring;
  seg.identify_phase(t, pose, u, measuring);
  if (!measuring || !has_frames_ || frames_seq_ == identify_sample_seq_) return;  // new samples only
  identify_sample_seq_ = frames_seq_;
  decode_wrench();
  if (ft_status_ & (ft::STATUS_SATURATED | ft::STATUS_FAULT)) return;
  Vec3 p;
  Mat3 R;
  estimated_pose(p, R);
  payload_est_.add(wrench_S_, R * p_.R_TS, p_.gravity_W);
}

bool ServoCore::identified(const Segment& seg) {
  PayloadEstimate e = payload_est_.solve();
  identify_uid_ = -1;
  char buf[320];
  if (e.samples < 50 || !(e.condition < 1e6) || !std::isfinite(e.mass_kg)) {
    std::snprintf(buf, sizeof buf, ": %d sensor samples, normal equations' condition %.3g (needs 50 samples and "
                  "below 1e6: more tilt_deg or longer stays)", e.samples, e.condition);
    fault("identify_payload " + seg.name + buf);
    return false;
  }
  if (e.mass_kg > p_.max_payload_kg) {
    std::snprintf(buf, sizeof buf, ": found %.3f kg, more than servo.max_payload_kg = %g", e.mass_kg,
                  p_.max_payload_kg);
    fault("identify_payload " + seg.name + buf);
    return false;
  }
  if (e.mass_kg <= 0.0) {  // nothing there (within the noise): no centre of mass to speak of
    e.mass_kg = 0.0;
    e.com_S = -p_.R_TS.transpose() * p_.p_TS;  // the tool point's, so that the model is the bare arm's
  }
  payload_ = e;
  payload_com_T_ = p_.R_TS * e.com_S + p_.p_TS;
  ++payload_seq_;
  auto num = [](double v) {
    char b[32];
    std::snprintf(b, sizeof b, "%.6g", v);
    return plant::json_number(std::strtod(b, nullptr));
  };
  auto vec = [&](const Eigen::Ref<const Eigen::VectorXd>& v) {
    std::string out = "[";
    for (Eigen::Index i = 0; i < v.size(); ++i) out += (i ? ", " : "") + num(v[i]);
    return out + "]";
  };
  event("payload_identified", "\"segment\": " + std::to_string(seq_.index) + ", \"mass_kg\": " + num(e.mass_kg) +
                                  ", \"com_m\": " + vec(payload_com_T_) + ", \"offset\": " + vec(e.offset) +
                                  ", \"residual_rms\": " + num(e.residual_rms) + ", \"condition\": " +
                                  num(e.condition) + ", \"samples\": " + std::to_string(e.samples));
  return true;
}

Vec6 ServoCore::contact_wrench_S(const Mat3& R_WS) const {
  if (!payload_seq_) return wrench_S_;
  return wrench_S_ - payload_.offset - payload_wrench_S(payload_.mass_kg, payload_.com_S, R_WS, p_.gravity_W);
}

VecN ServoCore::opspace(const Reference& ref, int m, const Gains& gains, const VecN* null_accel,
                        const ForceCommand* force) {
  // eq. 32 for a motion task (force null: Omega = I) or a force task (Omega of its direction)
  const Coefficients& c = *coeffs_;
  ref_now_ = ref;
  has_ref_now_ = true;
  Vec3 p;
  Mat3 R;
  estimated_pose(p, R);
  Vec3 d = p - ref.p;
  if (force) {  // the position along the force direction is the force's to decide
    const Vec3 n = force_->spec.n;
    d = d - d.dot(n) * n;
    if (force_->spec.has_free_axis && force_->engaged) d = d - d.dot(force_->spec.free_axis) * force_->spec.free_axis;
  }
  const bool free_ = force && force_->spec.comply && force_->engaged;
  const double err = free_ ? 0.0 : std::sqrt(d.dot(d));
  if (mode == Mode::RUNNING && err > p_.max_following_error_m) {
    char buf[96];
    std::snprintf(buf, sizeof buf, "following error %.1f mm beyond %.1f mm", 1e3 * err, 1e3 * p_.max_following_error_m);
    fault(buf);
  }
  Vec3 v, w;
  op_.twist(qd_, v, w);
  ori_err_ = orientation_error(R, ref.R);
  has_ori_err_ = true;
  Vec6 f_m = motion_command(p, R, v, w, ref, gains, m, ori_err_);
  if (gains.ki_pos > 0 || gains.ki_ori > 0) integral_term(d, m, gains, force != nullptr, f_m);
  Vec6 xdot, xd_des;
  xdot << v, w;
  xd_des << ref.v, ref.w;
  VecN tau;
  if (!null_accel && !force && !op_.second_order) {
    if (m == 6) {
      tau = motion_torque(terms_, c, 6, qd_, xdot, f_m, gains.kvq, qq_, q2_);
    } else {
      tau = motion_torque(terms_, c, 3, qd_, v, f_m.head<3>(), gains.kvq, qq_, q2_);
    }
  } else {
    const VecN g = (op_.second_order && c.has_derivatives) ? VecN(c.g + c.dg * (q_ - c.q)) : c.g;
    TaskMatrices tm;
    if (force) tm = force_->tm();
    if (m == 6) {
      tau = unified_torque(op_.J, c.Lambda6, c.A, c.B6, c.C6, g, qd_, xdot, f_m, gains, tm,
                           force ? &force->f_a : nullptr, null_accel, c.A_inv, qq_, q2_,
                           force ? &force->xdot_f : nullptr);
    } else {
      const Mat3N J3 = op_.J.topRows<3>();
      tau = unified_torque(J3, c.Lambda3, c.A, c.B3, c.C3, g, qd_, v, f_m.head<3>(), gains, tm,
                           force ? &force->f_a : nullptr, null_accel, c.A_inv, qq_, q2_,
                           force ? &force->xdot_f : nullptr);
    }
  }
  // friction feedforward at the joint velocity the reference asks for (and a guarded move's)
  if (force) xd_des = xd_des + force->xdot_f;
  VecN qd_des = m == 6 ? VecN(terms_.qd_per_xd6 * xd_des) : VecN(terms_.qd_per_xd3 * xd_des.head<3>());
  // a null-space task moves joints that no reference velocity tells of: the feedforward takes the
  // null-space part of the measured motion, (I - Jbar J) qd (Coulomb friction stalls it otherwise)
  if (null_accel) qd_des += qd_ - (m == 6 ? VecN(terms_.qd_per_xd6 * xdot) : VecN(terms_.qd_per_xd3 * v));
  return tau + friction_ff(qd_des);
}

void ServoCore::enter_stopping() {
  if (mode == Mode::WAIT_COEFFS) {
    mode = Mode::DONE;
    return;
  }
  if (coeffs_ && observer_.initialised) {
    Vec3 p;
    Mat3 R;
    estimated_pose(p, R);
    hold_ref_ = still(p, R);
    has_hold_ref_ = true;
  }
  mode = Mode::STOPPING;
  stop_cycles_ = shutdown_cycles_ = 0;
  event("stopping");
}

void ServoCore::fault_outputs() {
  // no torque from the law. DONE: shutdown. FAULT: CiA 402's fault reaction - quick stop while
  // the arm moves (at most FAULT_QUICK_STOP_S, at least 3 cycles), then disable voltage
  tau_.setZero();
  if (mode != Mode::FAULT) {
    cw_.setConstant(CW_SHUTDOWN);
    return;
  }
  ++fault_cycles;
  const bool moving = !qd_.allFinite() || qd_.cwiseAbs().maxCoeff() > BRAKING_RAD_S;
  const bool braking = fault_cycles * p_.period_s < FAULT_QUICK_STOP_S && (fault_cycles <= 3 || moving);
  cw_.setConstant(braking ? CW_QUICK_STOP : CW_DISABLE_VOLTAGE);
  drive_states_ = states_;
}

// --- records ------------------------------------------------------------------------------------

void ServoCore::record(const TimingRecord& t_in, int64_t kk) {
  // cycle kk's timing and task record (written during the next cycle's feedback wait, from state
  // that the next cycle has not touched yet); t_in carries the SYNC time in period_s and the
  // command time in command_latency_s
  const double t_sync = t_in.period_s;
  TimingRecord t = t_in;
  t.scheduled_s = t_in.scheduled_s - t0;
  t.woke_s = t_in.woke_s - t0;
  t.period_s = std::isnan(last_woke_) ? p_.period_s : t_in.woke_s - last_woke_;
  t.feedback_latency_s = std::isnan(t_in.feedback_latency_s) ? std::nan("") : t_in.feedback_latency_s - t_sync;
  t.command_latency_s = t_in.command_latency_s - t_sync;
  last_woke_ = t_in.woke_s;
  link_->timing(t);
  write_task_record(kk, t_sync, t_in.coeff_age_s);
}

void ServoCore::write_task_record(int64_t kk, double t_sync, double age) {
  TaskRecord r{};
  r.cycle = kk;
  r.t_s = p_.lockstep ? static_cast<double>(kk) * p_.period_s : t_sync - t0;
  r.segment = mode == Mode::RUNNING ? seq_.index : -1;
  r.mode = static_cast<int>(mode);
  r.saturated = saturated_;
  r.coeff_age_cycles = std::isfinite(age) ? age / p_.period_s : -1;
  if (coeffs_ && has_ref_now_) {
    Vec3 p;
    Mat3 R;
    estimated_pose(p, R);
    r.p_des = ref_now_.p;
    r.r_des = log_so3(ref_now_.R);
    r.p = p;
    r.ori_err = has_ori_err_ ? ori_err_ : orientation_error(R, ref_now_.R);
  } else {
    r.p_des = r.r_des = r.p = r.ori_err = Vec3::Zero();
  }
  r.q = q_;
  r.tau = tau_;
  decode_wrench();
  r.wrench_S = wrench_S_;
  const bool fc = mode == Mode::RUNNING && has_force_cmd_;
  r.f_des_W = fc ? force_cmd_.f_ref_W : Vec3::Zero();
  r.force_phase = fc ? force_cmd_.phase : NONE;
  link_->task(r);
}

}  // namespace opspace::servo
