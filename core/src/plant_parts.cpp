// The emulator's pure parts beside the drives: the modelled wire, the F/T sensor, the fault
// injector (each as its Python original did it, rule for rule).
#include <algorithm>
#include <cmath>
#include <cstdio>

#include "opspace/plant.hpp"

namespace opspace::plant {

const char* kind_name(FrameKind k) {
  static const char* names[] = {"any", "TPDO1", "TPDO2", "EMCY", "HEARTBEAT", "SDO_TX", "FT", "OTHER",
                                "NMT", "SYNC", "RPDO1", "FT_CMD", "SDO_RX", "MASTER_HEARTBEAT", "none"};
  return names[k];
}

// --- the wire -----------------------------------------------------------------------------------
//
// Our frames wait in a queue; whenever the wire goes idle, the lowest id among the ready ones goes
// next (CAN arbitration, non-preemptive) and is released at the instant its last bit leaves the
// wire. The master's frames occupy the wire too: one that arrives at t was on it during
// [t - duration, t]. In lockstep the master's frames follow the last frame.

double Wire::duration(uint32_t id, const uint8_t* data, int len) { return timing_.duration_s(id, data, len); }

bool Wire::is_feedback(uint32_t id) const {
  const uint32_t base = id & ids::FUNCTION_MASK, node = id & ids::NODE_MASK;
  return (base == ids::TPDO1 || base == ids::TPDO2) && node >= 1 && node <= static_cast<uint32_t>(last_feedback_node_);
}

void Wire::submit(double t_ready_s, uint32_t id, const uint8_t* data, int len) {
  Entry e{};
  e.ready = t_ready_s;
  e.seq = ++seq_;
  e.id = id;
  e.d = duration(id, data, len);
  e.len = static_cast<uint8_t>(len);
  std::copy(data, data + len, e.data);
  later_.push(e);
  if (has_head_ && head_.start > t_ready_s && id < head_.e.id) requeue_head();  // a higher priority came first
}

void Wire::requeue_head() {
  // with its ready time: a head chosen while the wire was idle may not be ready yet
  has_head_ = false;
  Entry e = head_.e;
  e.seq = ++seq_;
  e.d = head_.end - head_.start;
  later_.push(e);
}

bool Wire::next(Slot*& slot) {
  if (has_head_) {
    slot = &head_;
    return true;
  }
  if (ready_.empty() && later_.empty()) return false;
  double t = busy_until_s;
  if (ready_.empty()) t = std::max(t, later_.top().ready);
  while (!later_.empty() && later_.top().ready <= t) {
    ready_.push(later_.top());
    later_.pop();
  }
  const Entry e = ready_.top();
  ready_.pop();
  const double start = std::max(t, busy_until_s);
  head_ = Slot{start, start + e.d, e};
  has_head_ = true;
  slot = &head_;
  return true;
}

double Wire::observe_foreign(bool has_t_end, double t_end_s, uint32_t id, const uint8_t* data, int len) {
  const double d = duration(id, data, len);
  if (!has_t_end) t_end_s = std::max(busy_until_s, period.t_start_s) + d;
  if (has_head_ && head_.start > t_end_s - d) requeue_head();  // the master's frame took the wire first
  busy_until_s = std::max(busy_until_s, t_end_s);
  period.busy_s += d;
  period.frames += 1;
  return t_end_s;
}

bool Wire::next_release(double& t) {
  Slot* slot;
  if (!next(slot)) return false;
  t = slot->end;
  return true;
}

void Wire::release(double now_s, std::vector<Frame>& out) {
  out.clear();
  if (has_head_ && head_.end > now_s) return;  // the usual case
  Slot* slot;
  while (next(slot) && slot->end <= now_s) {
    has_head_ = false;
    const Slot s = *slot;
    busy_until_s = std::max(busy_until_s, s.end);
    period.busy_s += s.end - s.start;
    period.frames += 1;
    if (is_feedback(s.e.id)) period.feedback_done_s = s.end - period.t_start_s;
    Frame f{};
    f.id = s.e.id;
    f.len = s.e.len;
    std::copy(s.e.data, s.e.data + s.e.len, f.data);
    f.t_end = s.end;
    out.push_back(f);
  }
}

bool Wire::idle_at(double t_s) {
  Slot* slot;
  return !next(slot) || slot->start > t_s;
}

PeriodLoad Wire::new_period(double t_sync_s) {
  const PeriodLoad done = period;
  period = PeriodLoad{};
  period.t_start_s = t_sync_s;
  return done;
}

// --- the F/T sensor -----------------------------------------------------------------------------
//
// Counts at the DBC's calibration with a gauge offset a bias command tares away, seeded white
// noise (numpy's generator, so lockstep runs repeat), an optional first-order low-pass,
// saturation at the 16-bit range (status bit 0), "biased" in bit 1, a 16-bit sample counter. A
// bias command before the first sample tares the first sample.

FtSensor::FtSensor(const PlantParams& p)
    : rng_(p.ft_rng[0], p.ft_rng[1], p.ft_rng[2], p.ft_rng[3]), offset_(p.ft_offset), cutoff_hz_(p.ft_cutoff_hz) {
  noise_ << p.ft_noise_N, p.ft_noise_N, p.ft_noise_N, p.ft_noise_Nm, p.ft_noise_Nm, p.ft_noise_Nm;
}

void FtSensor::measure(const Vec6& wrench_S, double dt_s) {
  Vec6 raw;
  for (int i = 0; i < 6; ++i) raw[i] = wrench_S[i] + offset_[i] + noise_[i] * rng_.standard_normal();
  if (cutoff_hz_ > 0.0 && dt_s > 0.0) {
    const double a = 1.0 - std::exp(-2.0 * M_PI * cutoff_hz_ * dt_s);
    if (!has_filtered_) {
      filtered_ = raw;
      has_filtered_ = true;
    } else {
      filtered_ = filtered_ + a * (raw - filtered_);
    }
    raw = filtered_;
  }
  last_raw_ = raw;
  sampled = true;
  if (bias_pending_) {
    bias_ = raw;
    biased = true;
    bias_pending_ = false;
  }
  bool any_sat = false;
  for (int i = 0; i < 6; ++i) {
    bool sat;
    counts[i] = static_cast<int>(
        saturate_round((raw[i] - bias_[i]) * (i < 3 ? ft::COUNTS_PER_N : ft::COUNTS_PER_NM), -32768, 32767, &sat));
    any_sat |= sat;
  }
  status = (any_sat ? ft::STATUS_SATURATED : 0) | (biased ? ft::STATUS_BIASED : 0);
  sample = (sample + 1) & 0xFFFF;
}

bool FtSensor::command(int cmd) {
  if (cmd == ft::CMD_BIAS) {
    if (!sampled) {
      bias_pending_ = true;
    } else {
      bias_ = last_raw_;
      biased = true;
    }
  } else if (cmd == ft::CMD_CLEAR_BIAS) {
    bias_.setZero();
    biased = bias_pending_ = false;
  } else if (cmd != ft::CMD_REQUEST_SAMPLE) {
    return false;
  }
  return true;
}

// --- fault injection ----------------------------------------------------------------------------
//
// Asked about every frame the node queues (delay_s), is about to send (outgoing) or has just
// received (incoming), and once per step about timed faults. Every fault that happens is recorded
// with its physics time. The draws use Python's generator seeded from the plant seed.

FaultInjector::FaultInjector(const std::vector<FaultSpec>& specs, uint64_t seed)
    : specs_(specs), fired_(specs.size(), false), rng_(seed) {
  for (size_t i = 0; i < specs_.size(); ++i) {
    const auto k = specs_[i].kind;
    if (k == FaultSpec::DROP || k == FaultSpec::CORRUPT) frame_.push_back(static_cast<int>(i));
    if (k == FaultSpec::DELAY) delay_.push_back(static_cast<int>(i));
    if (k == FaultSpec::ENCODER_GLITCH) glitch_.push_back(static_cast<int>(i));
  }
}

void FaultInjector::emit(double t, const char* kind, int node, const char* frame, const std::string& detail) {
  events.push_back(FaultEvent{t, kind, node, frame, detail});
}

bool FaultInjector::outgoing(double t, FrameKind kind, int node, uint8_t* data, int len) {
  return frame_.empty() ? true : frame_fault(t, kind, node, data, len);
}

bool FaultInjector::incoming(double t, FrameKind kind, int node, uint8_t* data, int len) {
  return frame_.empty() ? true : frame_fault(t, kind, node, data, len);
}

double FaultInjector::delay_s(double t, FrameKind kind, int node) {
  double latency = 0.0;
  for (int i : delay_) {
    const auto& s = specs_[i];
    if (window(s, t) && matches(s, kind, node)) {
      latency += s.latency_s;
      char detail[64];
      std::snprintf(detail, sizeof detail, "+%.3f ms", s.latency_s * 1e3);
      emit(t, "delay", node, kind_name(kind), detail);
    }
  }
  return latency;
}

bool FaultInjector::frame_fault(double t, FrameKind kind, int node, uint8_t* data, int len) {
  for (int i : frame_) {
    const auto& s = specs_[i];
    if (!window(s, t) || !matches(s, kind, node)) continue;
    if (rng_.random() >= s.probability) continue;
    if (s.kind == FaultSpec::DROP) {
      emit(t, "drop", node, kind_name(kind), "frame dropped");
      return false;
    }
    if (len) {
      const uint64_t bit = rng_.randrange(static_cast<uint64_t>(8 * len));
      data[bit / 8] ^= static_cast<uint8_t>(1u << (bit % 8));
      emit(t, "corrupt", node, kind_name(kind), "bit " + std::to_string(bit) + " flipped");
    }
  }
  return true;
}

std::vector<const FaultSpec*> FaultInjector::due(double t) {
  std::vector<const FaultSpec*> out;
  for (size_t i = 0; i < specs_.size(); ++i) {
    const auto& s = specs_[i];
    if (s.kind == FaultSpec::DRIVE_FAULT && !fired_[i] && t >= s.at_s) {
      fired_[i] = true;
      char detail[32];
      std::snprintf(detail, sizeof detail, "EMCY 0x%04X", s.code);
      emit(t, "drive_fault", s.node, "-", detail);
      out.push_back(&s);
    }
  }
  return out;
}

double FaultInjector::next_event_s(double t) const {
  double next = 1e300;
  for (size_t i = 0; i < specs_.size(); ++i) {
    const auto& s = specs_[i];
    if (s.kind == FaultSpec::DRIVE_FAULT && !fired_[i]) {
      next = std::min(next, s.at_s);
    } else if (s.kind == FaultSpec::BUS_OFF) {
      if (s.at_s > t) next = std::min(next, s.at_s);
      if (s.at_s + s.duration_s > t) next = std::min(next, s.at_s + s.duration_s);
    }
  }
  return next;
}

int64_t FaultInjector::encoder_offset(double t, int node) {
  int64_t off = 0;
  for (int i : glitch_) {
    const auto& s = specs_[i];
    if (s.node == 0 || s.node == node) {
      const bool active = window(s, t);
      const int64_t key = static_cast<int64_t>(i) * 100 + node;
      if (active != active_end_[key]) {
        active_end_[key] = active;
        char detail[64];
        std::snprintf(detail, sizeof detail, "%s%+lld inc", active ? "start " : "end ", static_cast<long long>(s.offset_inc));
        emit(t, "encoder_glitch", node, "TPDO1", detail);
      }
      if (active) off += s.offset_inc;
    }
  }
  return off;
}

bool FaultInjector::bus_off(double t) {
  for (size_t i = 0; i < specs_.size(); ++i) {
    const auto& s = specs_[i];
    if (s.kind != FaultSpec::BUS_OFF) continue;
    const bool active = window(s, t);
    const int64_t key = -1 - static_cast<int64_t>(i);
    if (active != active_end_[key]) {
      active_end_[key] = active;
      emit(t, "bus_off", 0, "-", active ? "bus-off" : "recovered from bus-off");
    }
    if (active) return true;
  }
  return false;
}

}  // namespace opspace::plant
