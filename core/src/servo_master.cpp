// The servo's CiA 402 master, cyclic side (the SDO configuration before the cycles is python
// canopen's, controller/servo/master.py). Bad frames are counted (rx_malformed), never raised.
#include <cmath>
#include <cstring>

#include "opspace/io.hpp"
#include "opspace/servo.hpp"

namespace opspace::servo {

void Feedback::init(int n_drives) {
  n = n_drives;
  position_inc = velocity_inc_s = late_position_inc = VecN::Zero(n);
  statusword = late_statusword = IntN::Zero(n);
  got_position = got_velocity = got_late = BoolN::Constant(n, false);
}

void Feedback::reset() {
  got_position.setConstant(false);
  got_velocity.setConstant(false);
  got_late.setConstant(false);
  late_frames = 0;
  got_wrench = false;
  sample_after_sync = false;
  answer_closed = false;
  answer_frames = 0;
  emcy.clear();
  heartbeats.clear();
  last_frame_s = std::nan("");
}

void Master::init(FrameBus* bus, bool fd, const std::vector<DriveInfo>& drives, bool host_clock, bool use_velocity,
                  bool ft_sync) {
  bus_ = bus;
  fd_ = fd;
  n_ = static_cast<int>(drives.size());
  host_clock_timestamps = host_clock;
  use_drive_velocity_ = use_velocity;
  ft_every_sync = ft_sync;
  sync_and_rpdo_.clear();
  sync_and_rpdo_.push_back(make_frame(ids::SYNC, nullptr, 0, fd));
  const uint8_t zeros[4] = {0, 0, 0, 0};
  for (const auto& d : drives) sync_and_rpdo_.push_back(make_frame(ids::RPDO1 + d.node, zeros, 4, fd));
}

void Master::count(const char* key) {
  for (auto& [k, v] : counters)
    if (k == key) {
      ++v;
      return;
    }
  counters.emplace_back(key, 1);
}

double Master::send_sync(bool with_commands) {
  t_sync_wall_ = bus_->wall_now();
  t_sync_mono_ = monotonic_s();
  if (with_commands) {
    bus_->send(sync_and_rpdo_.data(), static_cast<int>(sync_and_rpdo_.size()));
  } else {
    bus_->send(sync_and_rpdo_.data(), 1);
  }
  ++cycle;
  have_note_ = false;
  return monotonic_s();
}

void Master::send_heartbeat() {
  const uint8_t state = nmt::OPERATIONAL;
  const CanFrame f = make_frame(ids::HEARTBEAT + ids::MASTER_NODE, &state, 1, fd_);
  bus_->send(&f, 1);
}

void Master::stage_commands(const IntN& controlwords, const VecN& torque_permille) {
  for (int j = 0; j < n_; ++j)
    encode_drive_command(sync_and_rpdo_[1 + j].data, static_cast<int>(controlwords[j]), torque_permille[j]);
}

void Master::send_commands() { bus_->send(sync_and_rpdo_.data() + 1, n_); }

bool Master::all_in(const Feedback& fb, const BoolN* expect, bool& expected_in) const {
  bool all = true;
  expected_in = true;
  for (int j = 0; j < n_; ++j) {
    const bool have = use_drive_velocity_ ? (fb.got_position[j] && fb.got_velocity[j]) : fb.got_position[j];
    all = all && have;
    if (expect && (*expect)[j]) expected_in = expected_in && have;
  }
  return all;
}

void Master::take_notes() {
  AnswerNote n;
  while (bus_->take_note(n)) {
    if (n.sync == cycle) {
      note_ = n;
      have_note_ = true;
    }  // an older one: its SYNC's answer was judged without it (the stall timeout)
  }
}

bool Master::noted_in(const Feedback& fb) const { return have_note_ && fb.answer_frames >= note_.frames; }

bool Master::collect_noted(Feedback& fb, double stall_end) {
  // the note first, then as many of this SYNC's PDOs as it says were sent: what is missing then
  // was lost (closed). Reading frames before the note came would take whatever followed the
  // answer (a delayed frame) whenever the note was slow: the run would depend on the host.
  // No note within the stall timeout is a stall (not closed).
  take_notes();
  while (!have_note_) {
    const double timeout = stall_end - monotonic_s();
    if (timeout <= 0 || !bus_->wait_note(timeout)) return false;
    take_notes();
  }
  CanFrame f;
  while (!noted_in(fb)) {
    const double timeout = stall_end - monotonic_s();
    if (timeout <= 0 || !bus_->recv(f, timeout)) return false;
    on_frame(f, fb, host_clock_timestamps && f.t_wall < t_sync_wall_, monotonic_s());
  }
  bool expected_in;
  const bool complete = all_in(fb, nullptr, expected_in);
  fb.answer_closed = !complete;
  return complete;
}

bool Master::collect(Feedback& fb, bool has_deadline, double deadline_s, double stall_s, bool has_grace,
                     double ft_grace_s, bool sample_closes_answer, const BoolN* expect) {
  const double stall_end = monotonic_s() + stall_s;
  if (bus_->has_notes()) return collect_noted(fb, stall_end);
  CanFrame f;
  for (;;) {
    bool expected_in;
    if (all_in(fb, expect, expected_in)) break;
    if (expect && expected_in) {
      fb.answer_closed = true;  // what was expected is in; a silent drive stays silent
      return false;
    }
    if (sample_closes_answer && ft_every_sync && fb.sample_after_sync) {
      fb.answer_closed = true;
      return false;
    }
    const double timeout = (has_deadline ? deadline_s : stall_end) - monotonic_s();
    if (timeout <= 0) return false;
    if (bus_->recv(f, timeout)) {
      on_frame(f, fb, host_clock_timestamps && f.t_wall < t_sync_wall_, monotonic_s());
    } else if (bus_->instant()) {
      return false;  // nothing more is coming: as at the stall timeout, at once
    }
  }
  if (has_grace && ft_every_sync) {
    const double ft_end = monotonic_s() + ft_grace_s;
    double timeout;
    while (!fb.sample_after_sync && (timeout = ft_end - monotonic_s()) > 0) {
      if (bus_->recv(f, timeout)) {
        on_frame(f, fb, host_clock_timestamps && f.t_wall < t_sync_wall_, monotonic_s());
      } else if (bus_->instant()) {
        break;
      }
    }
  }
  return true;
}

bool Master::collect_at(Feedback& fb, double deadline_s, double& woke_s) {
  sleep_until(deadline_s);
  woke_s = monotonic_s();
  const double deadline_wall = t_sync_wall_ + (deadline_s - t_sync_mono_);
  CanFrame f;
  while (bus_->recv(f, 0.0)) {
    if (f.t_wall > deadline_wall) {
      carried_.push_back(f);
    } else {
      on_frame(f, fb, f.t_wall < t_sync_wall_, t_sync_mono_ + (f.t_wall - t_sync_wall_));
    }
  }
  bool expected_in;
  return all_in(fb, nullptr, expected_in);
}

void Master::drain(Feedback& fb) {
  for (const CanFrame& c : carried_) on_frame(c, fb, true, monotonic_s());
  carried_.clear();
  CanFrame f;
  while (bus_->recv(f, 0.0)) on_frame(f, fb, true, monotonic_s());
}

void Master::on_frame(const CanFrame& f, Feedback& fb, bool late, double arrival_s) {
  if (!late && AnswerNote::counted(f)) ++fb.answer_frames;
  if (f.extended || f.remote || f.error) {
    count("rx_ignored");
    return;
  }
  const uint32_t cid = f.id, base = cid & ids::FUNCTION_MASK;
  const int node = static_cast<int>(cid & ids::NODE_MASK);
  if (base == ids::TPDO1 && node >= 1 && node <= n_) {
    int sw;
    int32_t pos;
    if (!decode_drive_feedback(f, sw, pos)) return count("rx_malformed");
    const int j = node - 1;
    if (late) {
      fb.late_statusword[j] = sw;
      fb.late_position_inc[j] = pos;
      fb.got_late[j] = true;
      ++fb.late_frames;
      return;
    }
    fb.statusword[j] = sw;
    fb.position_inc[j] = pos;
    fb.got_position[j] = true;
    fb.last_frame_s = arrival_s;
  } else if (base == ids::TPDO2 && node >= 1 && node <= n_) {
    if (late) return;  // a late velocity is of no use: the observer's own estimate has moved on
    int32_t vel;
    int torque;
    if (!decode_drive_feedback2(f, vel, torque)) return count("rx_malformed");
    fb.velocity_inc_s[node - 1] = vel;
    fb.got_velocity[node - 1] = true;
    fb.last_frame_s = arrival_s;
  } else if (cid == ids::TPDO1 + ids::ft_node(n_)) {
    int a[4];
    if (!decode_wrench_a(f, a)) return count("rx_malformed");
    std::memcpy(fb.wrench_a_pending, a, sizeof a);
    fb.has_wrench_a_pending = true;
  } else if (cid == ids::TPDO2 + ids::ft_node(n_)) {
    int b[4];
    if (!decode_wrench_b(f, b)) return count("rx_malformed");
    if (fb.has_wrench_a_pending) {  // a 0x287 without its 0x187 (lost) completes nothing
      std::memcpy(fb.wrench_a, fb.wrench_a_pending, sizeof fb.wrench_a);
      std::memcpy(fb.wrench_b, b, sizeof b);
      fb.has_wrench = true;
      fb.has_wrench_a_pending = false;
      fb.got_wrench = true;
      ++fb.wrench_seq;
      fb.sample_after_sync = fb.sample_after_sync || !late;
    }
  } else if (base == ids::EMCY && node) {
    Feedback::Emcy e{};
    if (!decode_emergency(f, e.code, e.reg, e.manufacturer)) return count("rx_malformed");
    e.node = node;
    fb.emcy.push_back(e);
    count("emcy");
  } else if (base == ids::HEARTBEAT && node != ids::MASTER_NODE) {
    int state;
    if (!decode_heartbeat(f, state)) return count("rx_malformed");
    fb.heartbeats.emplace_back(node, state);
    heartbeat_seen[node] = cycle;
  } else {
    count("rx_ignored");
  }
}

}  // namespace opspace::servo
