// The emulated CAN nodes: frames <-> drives, sensor and arm (see plant.hpp).
//
// Inputs:  NMT, SYNC, RPDO1 (drives), the F/T command, SDO requests, the master's heartbeat.
// Outputs: boot-up and heartbeats, TPDO1/TPDO2 of each drive at SYNC, the sensor's two frames,
//          EMCY, SDO answers - each released when it would have finished on the modelled wire.
// Every received frame is counted once in exactly one of rx_<kind>, rx_malformed (answered with
// EMCY 0x8210 for a PDO), rx_not_for_us or rx_dropped_injected; rx_frames is their sum.
#include <algorithm>
#include <Eigen/Geometry>
#include <charconv>
#include <cmath>
#include <cstdio>

#include "opspace/plant.hpp"

namespace opspace::plant {

using namespace cia402;

namespace {

constexpr double kInf = 1e300;

void heartbeat_payload(uint8_t* out, int state) { out[0] = static_cast<uint8_t>(state & 0x7F); }


std::string quoted(const std::string& s) {
  std::string out = "\"";
  for (char c : s) {
    if (c == '"' || c == '\\') out += '\\';
    out += c;
  }
  return out + "\"";
}

}  // namespace

std::string json_number(double v) {
  if (std::isnan(v)) return "NaN";
  if (std::isinf(v)) return v > 0 ? "Infinity" : "-Infinity";
  char buf[64];
  auto res = std::to_chars(buf, buf + sizeof buf, v, std::chars_format::scientific);
  std::string sci(buf, res.ptr);
  // Python's repr: the shortest digits; scientific below 1e-4 and from 1e16 on, else fixed
  const auto e = sci.find('e');
  const int exp10 = std::stoi(sci.substr(e + 1));
  if (exp10 < -4 || exp10 >= 16) return sci;
  std::string mant = sci.substr(0, e);
  const bool neg = mant[0] == '-';
  if (neg) mant.erase(0, 1);
  std::string digits;
  for (char c : mant)
    if (c != '.') digits += c;
  const int decpt = exp10 + 1;  // digits before the point
  std::string out;
  if (decpt <= 0) {
    out = "0." + std::string(static_cast<size_t>(-decpt), '0') + digits;
  } else if (decpt >= static_cast<int>(digits.size())) {
    out = digits + std::string(static_cast<size_t>(decpt) - digits.size(), '0') + ".0";
  } else {
    out = digits.substr(0, static_cast<size_t>(decpt)) + "." + digits.substr(static_cast<size_t>(decpt));
  }
  return neg ? "-" + out : out;
}

Plant::Plant(const PlantParams& params, const RobotModel& arm)
    : p_(params), arm_(arm), n_(params.n), ft_node_(ids::ft_node(params.n)), ft_(params),
      faults_(params.faults, params.fault_seed), wire_(params.timing, params.n) {
  tool_frame_ = arm_.frame("tool");
  if (arm_.has_frame("ft_sensor")) ft_frame_ = arm_.frame("ft_sensor");
  q_ = p_.q0;
  qd_ = VecN::Zero(n_);
  brake_anchor_ = p_.q0;
  tau_ = VecN::Zero(n_);
  brake_engaged_ = BoolN::Constant(n_, false);
  for (const auto& dp : p_.drives) {
    drives_.emplace_back(dp);
    drives_.back().heartbeat_producer_ms = p_.heartbeat_producer_ms;
    node_ids_.push_back(dp.node);
  }
  if (p_.ft_enabled) node_ids_.push_back(ft_node_);
  travel_m_per_rad_s_ = 1.5 * p_.dt * (arm_.chain_length_m(tool_frame_) + p_.face_radius_m);
  inc_per_rad_.resize(n_);
  qs_damping_.resize(n_);
  for (int j = 0; j < n_; ++j) {
    inc_per_rad_[j] = drives_[j].p.increments_per_rad();
    qs_damping_[j] = drives_[j].p.quick_stop_damping_Nms;
  }
  refresh_limits();
  refresh_drives();
}

void Plant::refresh_limits() {
  limit_check_ = false;
  for (int j = 0; j < n_; ++j) limit_check_ = limit_check_ || drives_[j].p.has_position_limit;
  // the joint box strictly inside both the hard stops and the drives' position limits (1e-9 rad
  // in): an arm inside it needs neither the stop torques nor the exact limit test
  VecN lo = p_.q_min, hi = p_.q_max;
  if (limit_check_) {
    limit_lo_.resize(n_);
    limit_hi_.resize(n_);
    for (int j = 0; j < n_; ++j) {
      if (!drives_[j].p.has_position_limit) {  // a drive without limits never trips on them
        limit_lo_[j] = -kInf;
        limit_hi_[j] = kInf;
        continue;
      }
      limit_lo_[j] = static_cast<double>(drives_[j].p.limit_lo);
      limit_hi_[j] = static_cast<double>(drives_[j].p.limit_hi);
      const double a = limit_lo_[j] / inc_per_rad_[j], b = limit_hi_[j] / inc_per_rad_[j];
      lo[j] = std::max(lo[j], std::min(a, b));
      hi[j] = std::min(hi[j], std::max(a, b));
    }
  }
  for (int j = 0; j < n_; ++j) {
    lo[j] += 1e-9;
    hi[j] -= 1e-9;
  }
  inside_mid_ = (lo + hi) / 2.0;
  inside_half_ = (hi - lo) / 2.0;
}

namespace {
const char* kCounterNames[] = {"rx_frames", "rx_not_for_us", "rx_dropped_injected", "rx_malformed", "rx_NMT", "rx_SYNC",
                               "rx_RPDO1", "rx_FT_CMD", "rx_SDO_RX", "rx_MASTER_HEARTBEAT", "sdo_protocol_errors",
                               "ft_commands", "ft_commands_unknown", "emcy_sent", "faults_injected",
                               "tx_delayed_injected", "tx_lost_bus_off", "tx_dropped_injected", "tx_frames",
                               "tx_errors"};
}  // namespace

std::map<std::string, int64_t> Plant::counters() const {
  std::map<std::string, int64_t> out;
  for (int i = 0; i < N_COUNTERS; ++i)
    if (counted_[i]) out[kCounterNames[i]] = counters_[i];
  return out;
}

// --- time ---------------------------------------------------------------------------------------

void Plant::boot() {
  uint8_t hb[1];
  heartbeat_payload(hb, nmt::BOOTUP);
  for (int nid : node_ids_) {
    queue(t_, ids::HEARTBEAT + nid, hb, 1);
    next_heartbeat_s_[nid] = t_;
  }
  refresh_drives();
}

void Plant::advance(double t_target_s) {
  const double dt = p_.dt;
  while (t_ + 0.5 * dt <= t_target_s) {
    const double t = t_;
    if (t >= next_event_s_) timed_events(t);
    VecN cmd = cmd_;
    if (any_quick_stop_) {
      for (int j = 0; j < n_; ++j)
        if (quick_stop_[j]) cmd[j] = std::min(std::max(-qs_damping_[j] * qd_[j], -peak_[j]), peak_[j]);
    }
    for (int j = 0; j < n_; ++j) tau_[j] += p_.alpha * (cmd[j] - tau_[j]);
    if (any_power_off_)
      for (int j = 0; j < n_; ++j)
        if (power_off_[j]) tau_[j] = 0.0;
    bool inside = true;
    for (int j = 0; j < n_; ++j) inside = inside && std::abs(q_[j] - inside_mid_[j]) < inside_half_[j];
    if (!inside && limit_check_) {
      bool out = false;
      for (int j = 0; j < n_; ++j) {
        const double inc = q_[j] * inc_per_rad_[j];
        out = out || (enabled_[j] && (inc < limit_lo_[j] || inc > limit_hi_[j]));
      }
      if (out) watchdog(t);
    }
    if (!p_.planes.empty()) contact_step();
    step(dt, inside);
  }
  heartbeats(t_);
  heartbeat_consumers(t_);
  if (any_quick_stop_) {
    bool changed = false;
    for (int j = 0; j < n_; ++j) {
      const State before = drives_[j].state;
      drives_[j].quick_stop_done(qd_[j]);
      changed = changed || drives_[j].state != before;
    }
    if (changed) refresh_drives();
  }
}

// one semi-implicit Euler step of the arm (plant_emulator/dynamics.py): friction (viscous and a
// smooth Coulomb), the hard stops outside the box, the engaged brakes (a spring-damper that slips
// at its holding torque), the tool wrench through ABA's fext
void Plant::step(double dt, bool inside) {
  VecN passive(n_);
  for (int j = 0; j < n_; ++j) {
    const double s = std::tanh(qd_[j] / p_.v_eps);
    passive[j] = -(p_.viscous[j] * qd_[j] + (s >= 0.0 ? p_.tc_pos[j] : p_.tc_neg[j]) * s);
  }
  if (!inside) {
    bool within = true;
    for (int j = 0; j < n_; ++j) within = within && q_[j] <= p_.q_max[j] && q_[j] >= p_.q_min[j];
    if (!within) {
      for (int j = 0; j < n_; ++j) {
        const double over = q_[j] - p_.q_max[j], under = p_.q_min[j] - q_[j];
        double stop = 0.0;
        if (over > 0.0) stop -= p_.k_stop * over + p_.c_stop * std::max(qd_[j], 0.0);
        if (under > 0.0) stop += p_.k_stop * under - p_.c_stop * std::min(qd_[j], 0.0);
        passive[j] += stop;
      }
    }
  }
  if (any_brake_engaged_) {
    for (int j = 0; j < n_; ++j) {
      if (!brake_engaged_[j]) continue;
      double tb = -p_.k_brake * (q_[j] - brake_anchor_[j]) - p_.c_brake * qd_[j];
      if (std::abs(tb) > p_.hold[j]) {
        tb = (tb > 0 ? 1.0 : -1.0) * p_.hold[j];
        // a slipping brake drags its anchor along: its spring never stores more than the holding torque
        brake_anchor_[j] = q_[j] + tb / p_.k_brake;
      }
      passive[j] += tb;
    }
  }
  VecN qdd;
  arm_.aba(q_, qd_, tau_ + passive, qdd);
  qd_ += dt * qdd;
  q_ += dt * qd_;
  t_ += dt;
}

void Plant::contact_step() {
  if (clearance_m_ > 0.0) {
    clearance_m_ -= travel_m_per_rad_s_ * qd_.cwiseAbs().sum();
    if (clearance_m_ > 0.0) return;  // f_ext_W is already zero: it was when the clearance was taken
  }
  ToolMotion m;
  arm_.frame_motion(q_, qd_, tool_frame_, m);
  const Vec6 f = contact_wrench(m);
  f_ext_W_ = f;
  arm_.set_frame_wrench(tool_frame_, m.p, f);
  const bool any = (f.array() != 0.0).any();
  if (!any) {
    double clear = kInf;
    for (const auto& pl : p_.planes) clear = std::min(clear, (m.p[0] * pl.n[0] + m.p[1] * pl.n[1] + m.p[2] * pl.n[2]) - pl.offset);
    clearance_m_ = (clear - p_.face_radius_m) - 1e-3;
  } else {
    clearance_m_ = 0.0;
  }
}

namespace {

struct Touch {
  double depth, nx, ny, nz;
};

// a point against a plane with a chamfered round hole (plant_emulator/environment.py's
// _hole_contacts): the top beyond the chamfer, the chamfer's 45 deg cone, the bore's wall, the bottom
int hole_contacts(const Plane& pl, double qx, double qy, double qz, Touch out[2]) {
  const double c = pl.hole_radius, w = pl.chamfer, depth = pl.depth;
  const double nx = pl.n[0], ny = pl.n[1], nz = pl.n[2];
  const double rx = qx - pl.center[0], ry = qy - pl.center[1], rz = qz - pl.center[2];
  const double h = rx * nx + ry * ny + rz * nz;
  if (h >= 0.0) return 0;
  const double below = -(w + depth) - h;
  int nfloor = 0;
  Touch floor{below, nx, ny, nz};
  if (below > 0.0) nfloor = 1;
  const double sx = rx - h * nx, sy = ry - h * ny, sz = rz - h * nz;
  const double rho = std::sqrt(sx * sx + sy * sy + sz * sz);
  if (rho < c) {
    if (nfloor) out[0] = floor;
    return nfloor;
  }
  const bool inside = rho >= c + w ? h < 0.0 : h < rho - c - w;
  if (!inside) return 0;
  const double ux = sx / rho, uy = sy / rho, uz = sz / rho;
  constexpr double kSqrtHalf = 0.70710678118654757;  // math.sqrt(0.5)
  double best = kInf, ox = nx, oy = ny, oz = nz;
  if (rho >= c + w) best = -h;
  if (w > 0.0 && 0.0 <= (rho - c) + (h + w) && (rho - c) + (h + w) <= 2.0 * w) {
    const double d = (rho - c - w - h) * kSqrtHalf;
    if (d < best) {
      best = d;
      ox = (nx - ux) * kSqrtHalf;
      oy = (ny - uy) * kSqrtHalf;
      oz = (nz - uz) * kSqrtHalf;
    }
  }
  if (h <= -w && rho - c < best) {
    best = rho - c;
    ox = -ux;
    oy = -uy;
    oz = -uz;
  }
  if (best == kInf) {
    if (nfloor) out[0] = floor;
    return nfloor;
  }
  out[0] = Touch{best, ox, oy, oz};
  if (nfloor) out[1] = floor;
  return 1 + nfloor;
}

}  // namespace

// the environment's wrench on the tool about the tool point, world axes: compliant planes
// (Hunt-Crossley style, never pulling; regularised Coulomb friction) against the tool point, or a
// flat face's four points at face_radius_m on the tool's +-x, +-y axes, a quarter each
Vec6 Plant::contact_wrench(const ToolMotion& m) const {
  const double px = m.p[0], py = m.p[1], pz = m.p[2];
  const double vx = m.v[0], vy = m.v[1], vz = m.v[2];
  double arms[4][3];
  int narms;
  double wx = 0.0, wy = 0.0, wz = 0.0;
  const double r = p_.face_radius_m;
  if (r > 0.0) {
    const double pts[4][2] = {{r, 0.0}, {-r, 0.0}, {0.0, r}, {0.0, -r}};
    wx = m.w[0];
    wy = m.w[1];
    wz = m.w[2];
    const Mat3& R = m.R;
    for (int i = 0; i < 4; ++i) {
      const double a = pts[i][0], b = pts[i][1];
      arms[i][0] = R(0, 0) * a + R(0, 1) * b;
      arms[i][1] = R(1, 0) * a + R(1, 1) * b;
      arms[i][2] = R(2, 0) * a + R(2, 1) * b;
    }
    narms = 4;
  } else {
    arms[0][0] = arms[0][1] = arms[0][2] = 0.0;
    narms = 1;
  }
  const double share = r > 0.0 ? 0.25 : 1.0;
  double fx = 0, fy = 0, fz = 0, mx = 0, my = 0, mz = 0;
  for (const auto& pl : p_.planes) {
    for (int i = 0; i < narms; ++i) {
      const double ax = arms[i][0], ay = arms[i][1], az = arms[i][2];
      const double qx = px + ax, qy = py + ay, qz = pz + az;
      Touch touches[2];
      int nt;
      if (!pl.hole) {
        touches[0] = Touch{pl.offset - (qx * pl.n[0] + qy * pl.n[1] + qz * pl.n[2]), pl.n[0], pl.n[1], pl.n[2]};
        nt = 1;
      } else {
        nt = hole_contacts(pl, qx, qy, qz, touches);
      }
      for (int k = 0; k < nt; ++k) {
        const Touch& tc = touches[k];
        if (tc.depth <= 0.0) continue;
        const double nx = tc.nx, ny = tc.ny, nz = tc.nz;
        const double ux = vx + wy * az - wz * ay, uy = vy + wz * ax - wx * az, uz = vz + wx * ay - wy * ax;
        const double vn = ux * nx + uy * ny + uz * nz;
        const double fn = share * (pl.k * tc.depth - pl.c * vn);
        if (fn <= 0.0) continue;  // it never pulls
        const double tx = ux - vn * nx, ty = uy - vn * ny, tz = uz - vn * nz;
        const double scale = pl.mu * fn / std::max(std::sqrt(tx * tx + ty * ty + tz * tz), 1e-3);
        const double gx = fn * nx - scale * tx, gy = fn * ny - scale * ty, gz = fn * nz - scale * tz;
        fx = fx + gx;
        fy = fy + gy;
        fz = fz + gz;
        mx = mx + (ay * gz - az * gy);
        my = my + (az * gx - ax * gz);
        mz = mz + (ax * gy - ay * gx);
      }
    }
  }
  Vec6 out;
  out << fx, fy, fz, mx, my, mz;
  return out;
}

void Plant::refresh_commands() {
  bool same = static_cast<int>(states_.size()) == n_;
  for (int j = 0; same && j < n_; ++j) same = states_[j] == drives_[j].state;
  if (!same) {
    refresh_drives();
    return;
  }
  for (int j = 0; j < n_; ++j) cmd_[j] = enabled_[j] ? drives_[j].torque_cmd_link_Nm : 0.0;
}

void Plant::refresh_drives() {
  heartbeat_due_s_ = consumer_trip_s_ = -kInf;
  states_.assign(n_, 0);
  enabled_ = quick_stop_ = power_off_ = BoolN::Constant(n_, false);
  cmd_ = peak_ = VecN::Zero(n_);
  BoolN brakes = BoolN::Constant(n_, false);
  double next = faults_.next_event_s(t_);
  for (int j = 0; j < n_; ++j) {
    const Drive& d = drives_[j];
    const State s = d.state;
    states_[j] = s;
    enabled_[j] = s == OPERATION_ENABLED;
    quick_stop_[j] = s == QUICK_STOP_ACTIVE;
    power_off_[j] = s == FAULT || s == FAULT_REACTION_ACTIVE || s == SWITCH_ON_DISABLED;
    cmd_[j] = enabled_[j] ? d.torque_cmd_link_Nm : 0.0;
    peak_[j] = std::abs(d.max_torque_permille * d.link_Nm_per_permille());
    brakes[j] = d.brake_engaged();
    if ((s == OPERATION_ENABLED || s == QUICK_STOP_ACTIVE) && d.p.sync_timeout_s > 0 && d.has_last_sync)
      next = std::min(next, d.last_sync_s + d.p.sync_timeout_s);
  }
  any_quick_stop_ = quick_stop_.any();
  any_power_off_ = power_off_.any();
  set_brakes(brakes);
  next_event_s_ = next;
}

void Plant::set_brakes(const BoolN& engaged_in) {
  any_brake_engaged_ = false;
  for (int j = 0; j < n_; ++j) {
    const bool engaged = engaged_in[j] && p_.has_brake[j];
    if (engaged && !brake_engaged_[j]) brake_anchor_[j] = q_[j];  // a brake that closes anchors here
    brake_engaged_[j] = engaged;
    any_brake_engaged_ = any_brake_engaged_ || engaged;
  }
}

void Plant::timed_events(double t) {
  const auto due = faults_.due(t);
  take_fault_events();
  for (const FaultSpec* s : due) fault_drive(s->node, s->code, SRC_INJECTED);
  const bool off = faults_.bus_off(t);
  take_fault_events();
  if (off != bus_off_) {
    bus_off_ = off;
    if (!off)
      for (const auto& d : drives_)
        send_emcy(Drive::Emcy{true, d.p.node, t, EMCY_BUS_OFF_RECOVERED, ERR_REG_COMMUNICATION, SRC_BUS_OFF});
  }
  watchdog(t);
}

void Plant::watchdog(double t) {
  for (int j = 0; j < n_; ++j) {
    const auto rec = drives_[j].check_watchdogs(t, q_[j]);
    if (rec.valid) send_emcy(rec);
  }
  refresh_drives();
}

void Plant::heartbeat_consumers(double t) {
  if (t < consumer_trip_s_) return;
  double trip_min = kInf;
  for (const auto& d : drives_)
    if (d.heartbeat_consumer_ms > 0 && d.has_master_heartbeat)
      trip_min = std::min(trip_min, d.last_master_heartbeat_s + d.heartbeat_consumer_ms * 1e-3);
  // a lower bound (the exact test below is the drive's own): no consumer can trip before it
  consumer_trip_s_ = trip_min - 1e-6;
  for (auto& d : drives_) {
    if (d.heartbeat_consumer_ms > 0 && d.has_master_heartbeat && t - d.last_master_heartbeat_s > d.heartbeat_consumer_ms * 1e-3) {
      const double trip = d.last_master_heartbeat_s + d.heartbeat_consumer_ms * 1e-3;
      const auto rec = d.check_watchdogs(trip + 1e-9, q_[d.p.node - 1]);
      if (rec.valid) send_emcy(rec);
      refresh_drives();
    }
  }
}

void Plant::heartbeats(double t) {
  if (t < heartbeat_due_s_) return;
  double due = kInf;
  for (int nid : node_ids_) {
    const int period_ms = nid == ft_node_ ? p_.heartbeat_producer_ms : drives_[nid - 1].heartbeat_producer_ms;
    auto it = next_heartbeat_s_.find(nid);
    if (period_ms <= 0 || it == next_heartbeat_s_.end()) continue;
    double last = it->second;
    const double period = period_ms * 1e-3;
    while (last + period <= t) {
      last += period;
      uint8_t hb[1];
      heartbeat_payload(hb, nid == ft_node_ ? ft_nmt_ : drives_[nid - 1].nmt);
      queue(last, ids::HEARTBEAT + nid, hb, 1);
    }
    it->second = last;
    due = std::min(due, last + period);
  }
  heartbeat_due_s_ = due;
}

// --- receive ------------------------------------------------------------------------------------

FrameKind Plant::classify(uint32_t id) const {
  if (id == ids::NMT) return K_NMT;
  if (id == ids::SYNC) return K_SYNC;
  if (id == ids::HEARTBEAT + ids::MASTER_NODE) return K_MASTER_HEARTBEAT;
  const int node = static_cast<int>(id & ids::NODE_MASK);
  const uint32_t base = id & ids::FUNCTION_MASK;
  if (node >= 1 && node <= n_) {
    if (base == ids::RPDO1) return K_RPDO1;
    if (base == ids::SDO_RX) return K_SDO_RX;
  }
  if (node == ft_node_ && p_.ft_enabled) {
    if (base == ids::RPDO1) return K_FT_CMD;
    if (base == ids::SDO_RX) return K_SDO_RX;
  }
  return K_NONE;
}

FrameKind Plant::tx_kind(uint32_t id) const {
  const uint32_t base = id & ids::FUNCTION_MASK, node = id & ids::NODE_MASK;
  if (node == static_cast<uint32_t>(ft_node_) && (base == ids::TPDO1 || base == ids::TPDO2)) return K_FT;
  switch (base) {
    case ids::TPDO1: return K_TPDO1;
    case ids::TPDO2: return K_TPDO2;
    case ids::EMCY: return K_EMCY;
    case ids::HEARTBEAT: return K_HEARTBEAT;
    case ids::SDO_TX: return K_SDO_TX;
    default: return K_OTHER;
  }
}

void Plant::handle(const CanFrame& frame, double t) {
  inc(RX_FRAMES);
  if (frame.error || frame.remote || frame.extended || (frame.fd && !wire_.timing().fd)) {
    inc(RX_NOT_FOR_US);
    return;
  }
  const FrameKind kind = classify(frame.id);
  if (kind == K_NONE) {
    inc(RX_NOT_FOR_US);
    return;
  }
  answer_fd_ = frame.fd;  // every frame the nodes take is the master's
  if (kind != K_SYNC) wire_.observe_foreign(!p_.lockstep, t, frame.id, frame.data, frame.len);
  if (kind == K_SYNC) ++wire_syncs_;
  if (bus_off_) {
    inc(RX_DROPPED_INJECTED);
    return;
  }
  CanFrame f = frame;
  const int node = static_cast<int>(f.id & ids::NODE_MASK);
  const bool keep = faults_.incoming(t, kind, node, f.data, f.len);
  take_fault_events();
  if (!keep) {
    inc(RX_DROPPED_INJECTED);
    return;
  }
  if (!dispatch(kind, f, t)) {
    inc(RX_MALFORMED);
    if (kind == K_RPDO1 || kind == K_FT_CMD)
      send_emcy(Drive::Emcy{true, node, t, EMCY_PDO_LENGTH, ERR_REG_GENERIC | ERR_REG_COMMUNICATION, SRC_PDO_LENGTH});
    return;
  }
  switch (kind) {
    case K_NMT: inc(RX_NMT); break;
    case K_SYNC: inc(RX_SYNC); break;
    case K_RPDO1: inc(RX_RPDO1); break;
    case K_FT_CMD: inc(RX_FT_CMD); break;
    case K_SDO_RX: inc(RX_SDO_RX); break;
    default: inc(RX_MASTER_HEARTBEAT); break;
  }
}

bool Plant::dispatch(FrameKind kind, const CanFrame& f, double t) {
  const int node = static_cast<int>(f.id & ids::NODE_MASK);
  switch (kind) {
    case K_SYNC:
      if (f.len > 1) return false;
      on_sync(t);
      return true;
    case K_RPDO1: {
      int cw, target;
      if (!decode_drive_command(f, cw, target)) return false;
      drives_[node - 1].on_rpdo(cw, target);
      return true;
    }
    case K_NMT: {
      int command, target;
      if (!decode_nmt(f, command, target)) return false;
      if (command != nmt::START && command != nmt::STOP && command != nmt::ENTER_PRE_OPERATIONAL &&
          command != nmt::RESET_NODE && command != nmt::RESET_COMMUNICATION)
        return false;
      nmt_command(command, target, t);
      return true;
    }
    case K_SDO_RX: {
      if (f.len != 8) return false;
      if (nmt_state(node) == nmt::STOPPED) return true;  // SDO is not served in NMT stopped
      SdoRequest r{};
      r.id = f.id;
      std::copy(f.data, f.data + 8, r.data);
      r.t = t;
      sdo_requests.push_back(r);
      return true;
    }
    case K_FT_CMD: {
      int cmd;
      if (!decode_ft_command(f, cmd)) return false;
      if (ft_nmt_ == nmt::OPERATIONAL) ft_command(cmd);
      return true;
    }
    case K_MASTER_HEARTBEAT: {
      int state;
      if (!decode_heartbeat(f, state)) return false;
      for (auto& d : drives_) {
        d.has_master_heartbeat = true;
        d.last_master_heartbeat_s = t;
      }
      consumer_trip_s_ = -kInf;
      return true;
    }
    default: return true;
  }
}

int Plant::nmt_state(int node) const { return node == ft_node_ ? ft_nmt_ : drives_[node - 1].nmt; }

void Plant::nmt_command(int command, int node, double t) {
  std::vector<int> targets;
  const auto& all = node_ids_;
  if (node == 0) {
    targets = all;
  } else if (std::find(all.begin(), all.end(), node) != all.end()) {
    targets.push_back(node);
  }
  for (int nid : targets) {
    int next;
    if (command == nmt::START) {
      next = nmt::OPERATIONAL;
    } else if (command == nmt::STOP) {
      next = nmt::STOPPED;
    } else if (command == nmt::ENTER_PRE_OPERATIONAL) {
      next = nmt::PRE_OPERATIONAL;
    } else {
      next = nmt::PRE_OPERATIONAL;
      uint8_t hb[1];
      heartbeat_payload(hb, nmt::BOOTUP);
      queue(t, ids::HEARTBEAT + nid, hb, 1);
      next_heartbeat_s_[nid] = t;
    }
    if (nid == ft_node_) {
      ft_nmt_ = next;
      continue;
    }
    Drive& d = drives_[nid - 1];
    if (next != nmt::OPERATIONAL && (d.state == OPERATION_ENABLED || d.state == QUICK_STOP_ACTIVE))
      send_emcy(d.fault(EMCY_COMMUNICATION, ERR_REG_GENERIC | ERR_REG_COMMUNICATION, t, SRC_NMT));
    if (command == nmt::RESET_NODE) {
      d.state = SWITCH_ON_DISABLED;
      d.error_code = d.error_register = 0;
      d.heartbeat_consumer_ms = 0;
    }
    d.on_nmt(next);
  }
  refresh_drives();
}

// --- SYNC ---------------------------------------------------------------------------------------

// sample every encoder and the F/T sensor at t, send the TPDOs, then apply the commands latched
// during the last period (CST: received in period k, applied at SYNC k+1)
void Plant::on_sync(double t) {
  ++sync_count_;
  if (sync_count_ == 1) {
    // configuration traffic before the first SYNC has long finished on a real wire (in lockstep
    // virtual time stood still meanwhile): the wire is idle at the first SYNC
    wire_.busy_until_s = std::min(wire_.busy_until_s, t);
  }
  const double dt_sync = has_last_sync_ ? t - last_sync_s_ : p_.sync_period_s;
  has_last_sync_ = true;
  last_sync_s_ = t;
  const PeriodLoad load = wire_.new_period(t);
  wire_.observe_foreign(!p_.lockstep, t, ids::SYNC, nullptr, 0);
  if (sync_count_ > 1) loads.push_back(LoadRecord{last_sync_wire_, load});  // the period the last SYNC began
  last_sync_wire_ = wire_syncs_;
  for (int j = 0; j < n_; ++j) {
    Drive& d = drives_[j];
    d.encoder_offset_inc = faults_.encoder_offset(t, d.p.node);
    take_fault_events();
    d.sample(q_[j], t);
    d.torque_link_Nm = tau_[j];
  }
  for (int j = 0; j < n_; ++j) {
    Drive& d = drives_[j];
    if (d.nmt == nmt::OPERATIONAL) {
      uint8_t buf[8];
      encode_drive_feedback(buf, d.statusword(), d.position_inc);
      queue(t, ids::TPDO1 + d.p.node, buf, 6);
      if (d.tpdo2_enabled) {
        encode_drive_feedback2(buf, d.velocity_inc_s, d.torque_actual_permille());
        queue(t, ids::TPDO2 + d.p.node, buf, 6);
      }
    }
    const auto rec = d.on_sync(t);
    if (rec.valid) send_emcy(rec);
  }
  refresh_commands();
  if (p_.ft_enabled && p_.ft_every_sync && ft_nmt_ == nmt::OPERATIONAL) {
    // the sensor's frames come last in arbitration order: sampled from the state at SYNC once
    // the drives' frames are queued (after_sync)
    has_pending_ft_ = true;
    pending_ft_t_ = t;
    pending_ft_dt_ = dt_sync;
    pending_ft_q_ = q_;
    pending_ft_f_ = f_ext_W_;
  }
  if (p_.truth_every_n_syncs && wire_syncs_ % p_.truth_every_n_syncs == 0) {
    pending_truth_ = truth();
    has_pending_truth_ = true;
  }
}

void Plant::after_sync() {
  // after a stall the drives answer each SYNC of a backlog, the sensor only the last: a sample
  // is two frames the master pairs in order, and a backlog's samples would interleave
  if (has_pending_ft_) {
    has_pending_ft_ = false;
    ft_sample(pending_ft_t_, pending_ft_dt_, pending_ft_q_, pending_ft_f_);
  }
}

void Plant::ft_sample(double t, double dt, const VecN& q, const Vec6& f_ext) {
  wrench_S_ = sensor_wrench(q, f_ext);
  ft_.measure(wrench_S_, dt);
  uint8_t a[8], b[8];
  encode_wrench(a, b, ft_.counts, ft_.status, ft_.sample);
  queue(t, ids::TPDO1 + ft_node_, a, 8);
  queue(t, ids::TPDO2 + ft_node_, b, 8);
}

// the wrench the tool side exerts on the sensor, sensor frame, about its origin: the contact
// force at the tool point and a payload's weight at its centre of mass, through the rigid tool
Vec6 Plant::sensor_wrench(const VecN& q, const Vec6& f_ext_W) {
  if (!p_.payload_kg && !(f_ext_W.array() != 0.0).any()) return Vec6::Zero();
  Mat3 R_WS, R_WT;
  Vec3 p_WS, p_WT;
  arm_.frame_placements(q, ft_frame_, tool_frame_, R_WS, p_WS, R_WT, p_WT);
  const Vec3 f_tool = f_ext_W.head<3>();
  Vec3 f = f_tool;
  Vec3 tau = f_ext_W.tail<3>() + (p_WT - p_WS).cross(f_tool);
  if (p_.payload_kg) {
    const Vec3 weight(0.0, 0.0, -9.81 * p_.payload_kg);
    const Vec3 com = R_WT * p_.payload_com_m + p_WT;
    f += weight;
    tau += (com - p_WS).cross(weight);
  }
  Vec6 out;
  out.head<3>() = R_WS.transpose() * f;
  out.tail<3>() = R_WS.transpose() * tau;
  return out;
}

bool Plant::ft_command(int cmd) {
  const bool ok = ft_.command(cmd);
  if (ok && cmd == ft::CMD_REQUEST_SAMPLE) ft_sample(t_, p_.sync_period_s, q_, f_ext_W_);
  inc(ok ? FT_COMMANDS : FT_COMMANDS_UNKNOWN);
  return ok;
}

// --- faults and EMCY ----------------------------------------------------------------------------

void Plant::fault_drive(int node, int code, cia402::Source source) {
  for (auto& d : drives_)
    if (node == 0 || node == d.p.node) send_emcy(d.fault(code, ERR_REG_GENERIC, t_, source));
}

void Plant::send_emcy(const Drive::Emcy& rec) {
  ++emcy_sent_;
  inc(EMCY_SENT);
  uint8_t manufacturer[5], buf[8];
  emcy_manufacturer(rec.source, rec.t_s, manufacturer);
  encode_emergency(buf, rec.code, rec.reg, manufacturer);
  queue(rec.t_s, ids::EMCY + rec.node, buf, 8);
  refresh_drives();
  std::string ev = "{\"type\": \"emcy\", \"t_s\": " + json_number(rec.t_s) + ", \"node\": " + std::to_string(rec.node) +
                   ", \"code\": " + std::to_string(rec.code) + ", \"register\": " + std::to_string(rec.reg) +
                   ", \"source\": " + quoted(source_name(rec.source)) + ", \"sync_count\": " + std::to_string(sync_count_);
  if (rec.node >= 1 && rec.node <= n_) {
    const Drive& d = drives_[rec.node - 1];
    ev += ", \"last_sync_s\": " + (d.has_last_sync ? json_number(d.last_sync_s) : std::string("null")) +
          ", \"state\": " + quoted(name(d.state)) + ", \"torque_cmd_Nm\": " + json_number(d.torque_cmd_link_Nm) +
          ", \"brake_engaged\": " + (d.brake_engaged() ? "true" : "false");
  }
  events.push_back(ev + "}");
}

void Plant::take_fault_events() {
  auto& log = faults_.events;
  for (; fault_events_seen_ < log.size(); ++fault_events_seen_) {
    const auto& e = log[fault_events_seen_];
    ++faults_injected_;
    inc(FAULTS_INJECTED);
    events.push_back("{\"type\": \"fault_injected\", \"t_s\": " + json_number(e.t_s) + ", \"kind\": " + quoted(e.kind) +
                     ", \"node\": " + std::to_string(e.node) + ", \"frame\": " + quoted(e.frame) +
                     ", \"detail\": " + quoted(e.detail) + "}");
  }
}

// --- transmit -----------------------------------------------------------------------------------

void Plant::queue(double t, uint32_t id, const uint8_t* data, int len) {
  if (faults_.delays()) {
    const double latency = faults_.delay_s(t, tx_kind(id), static_cast<int>(id & ids::NODE_MASK));
    take_fault_events();
    if (latency > 0.0) {
      t += latency;
      inc(TX_DELAYED_INJECTED);
    }
  }
  wire_.submit(t, id, data, len);
}

void Plant::submit(double t, uint32_t id, const uint8_t* data, int len) { queue(t, id, data, len); }

void Plant::after_sdo(bool ok) {
  if (!ok) inc(SDO_PROTOCOL_ERRORS);
  refresh_drives();  // an SDO write may have changed a drive (controlword, limits)
}

void Plant::release(double now_s, std::vector<CanFrame>& out) {
  out.clear();
  released_at_.clear();
  wire_.release(now_s, released_);
  const bool fd = wire_.timing().fd && answer_fd_;
  for (auto& w : released_) {
    const FrameKind kind = tx_kind(w.id);
    if (bus_off_) {
      inc(TX_LOST_BUS_OFF);
      continue;
    }
    const bool ok = faults_.outgoing(w.t_end, kind, static_cast<int>(w.id & ids::NODE_MASK), w.data, w.len);
    take_fault_events();
    if (!ok) {
      inc(TX_DROPPED_INJECTED);
      continue;
    }
    out.push_back(make_frame(w.id, w.data, w.len, fd));
    released_at_.push_back(w.t_end);
  }
}

AnswerNote Plant::answer_note(const std::vector<CanFrame>& released, size_t sent) const {
  AnswerNote note;
  note.sync = wire_syncs_;  // lockstep: SYNC k at k periods, the next one at k + 1
  const double next_sync_s = static_cast<double>(wire_syncs_ + 1) * p_.sync_period_s;
  for (size_t i = 0; i < sent && i < released.size(); ++i) note.add(released[i], released_at_[i], next_sync_s);
  return note;
}

void Plant::background(double now_s) {
  // not "when nothing is queued": a frame a delay fault holds back is queued for its whole window
  if (has_pending_truth_ && wire_.idle_at(now_s)) {
    has_pending_truth_ = false;
    truths.push_back(pending_truth_);
  }
}

// --- SDO objects --------------------------------------------------------------------------------

bool Plant::drive_get(int j, const std::string& f, double& v) const {
  const Drive& d = drives_.at(static_cast<size_t>(j));
  if (f == "statusword") v = d.statusword();
  else if (f == "position_inc") v = static_cast<double>(d.position_inc);
  else if (f == "velocity_inc_s") v = d.velocity_inc_s;
  else if (f == "torque_actual_permille") v = d.torque_actual_permille();
  else if (f == "mode_display") v = d.mode_display;
  else if (f == "mode") v = d.mode;
  else if (f == "error_code") v = d.error_code;
  else if (f == "error_register") v = d.error_register;
  else if (f == "target_permille") v = d.target_permille;
  else if (f == "brake_engaged") v = d.brake_engaged() ? 1 : 0;
  else if (f == "cycle_period_s") v = d.p.cycle_period_s;
  else if (f == "controlword") v = d.controlword;
  else if (f == "heartbeat_producer_ms") v = d.heartbeat_producer_ms;
  else if (f == "heartbeat_consumer_ms") v = d.heartbeat_consumer_ms;
  else if (f == "tpdo2_enabled") v = d.tpdo2_enabled ? 1 : 0;
  else if (f == "rated_torque_mNm") v = d.rated_torque_mNm;
  else if (f == "max_torque_permille") v = d.max_torque_permille;
  else return false;
  return true;
}

bool Plant::drive_set(int j, const std::string& f, double value) {
  Drive& d = drives_.at(static_cast<size_t>(j));
  const int v = static_cast<int>(value);
  if (f == "mode") return d.set_mode(v);
  if (f == "controlword") d.write_controlword(v);
  else if (f == "target_permille") d.target_permille = v;
  else if (f == "rated_torque_mNm") {
    if (value <= 0) return false;
    d.rated_torque_mNm = v;
  } else if (f == "max_torque_permille") d.max_torque_permille = v;
  else if (f == "heartbeat_consumer_ms") d.heartbeat_consumer_ms = v & 0xFFFF;
  else if (f == "heartbeat_producer_ms") d.heartbeat_producer_ms = v;
  else if (f == "tpdo2_enabled") d.tpdo2_enabled = v != 0;
  else if (f == "rpdo_watchdog_periods") d.p.rpdo_watchdog_periods = v;  // 0x2001 (0: off)
  else if (f == "sync_timeout_s") d.p.sync_timeout_s = value;           // 0x2002 (0: off)
  else if (f == "cycle_period_s") d.p.cycle_period_s = value;           // 0x1006 (0: not monitored)
  else if (f == "quick_stop_option") d.p.quick_stop_option = v;         // 0x605A
  else if (f == "limit_lo" || f == "limit_hi") {                        // 0x607D:1, :2
    (f == "limit_lo" ? d.p.limit_lo : d.p.limit_hi) = static_cast<int64_t>(value);
    d.p.has_position_limit = true;
    refresh_limits();
  } else return false;
  return true;
}

// --- reporting ----------------------------------------------------------------------------------

Truth Plant::truth() const {
  Truth tr;
  tr.t_s = t_;
  tr.sync_count = wire_syncs_;
  tr.q = q_;
  tr.qd = qd_;
  tr.tau = tau_;
  tr.f_ext_W = f_ext_W_;
  for (int j = 0; j < n_; ++j) {
    tr.drive_state[j] = drives_[j].state;
    tr.brake_engaged[j] = brake_engaged_[j] ? 1.0 : 0.0;
  }
  return tr;
}

double Plant::energy_J() {
  double springs = 0.0;
  for (int j = 0; j < n_; ++j) {
    const double pen = std::max(q_[j] - p_.q_max[j], 0.0) + std::max(p_.q_min[j] - q_[j], 0.0);
    springs += pen * pen;
  }
  return arm_.kinetic_energy(q_, qd_) + arm_.potential_energy(q_) + 0.5 * p_.k_stop * springs;
}

}  // namespace opspace::plant
