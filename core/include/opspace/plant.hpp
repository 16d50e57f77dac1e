// The emulated CAN nodes: CiA 402 drives and the wrist F/T sensor around the arm's dynamics.
//
// A synchronous object (no thread, no I/O): frames in (handle), physics time forward (advance),
// frames out (release) in wire order at the instants they finish on the modelled wire. The
// runners (plant_host.cpp: real time on a socket, lockstep; lockstep.cpp: in one process with
// the servo) own the clock. SDO requests are queued for the canopen object dictionaries on the
// Python side (plant_emulator/dictionary.py), which answer through submit().
//
// The Python emulator this replaced (tests/oracles/plant: node.py, drive.py, dynamics.py,
// environment.py, ft_sensor.py, faults.py, wire.py) is the reference of every rule here; the
// module docstrings of those files describe the model, and tests/test_plant_core.py checks the
// core against it frame for frame.
#pragma once

#include <cstdint>
#include <algorithm>
#include <deque>
#include <map>
#include <queue>
#include <string>
#include <unordered_map>
#include <vector>

#include "opspace/can.hpp"
#include "opspace/cia402.hpp"
#include "opspace/model.hpp"
#include "opspace/rng.hpp"
#include "opspace/timing.hpp"

namespace opspace::plant {

// --- configuration (plant_emulator/config.py, resolved on the Python side) ---------------------

struct DriveParams {
  int node = 1;
  double gear_ratio = 1.0;  // signed, motor rad per link rad
  int encoder_cpr = 4096;
  int rated_torque_mNm = 1000;  // 0x6076
  int max_torque_permille = 1000;  // 0x6072
  int rpdo_watchdog_periods = 5;
  double sync_timeout_s = 0.05;
  double cycle_period_s = 0.0;  // 0x1006: the SYNC period the drive monitors (0: none)
  int quick_stop_option = 6;
  double quick_stop_damping_Nms = 1.0;
  bool over_torque_fault = false;
  bool has_position_limit = false;
  int64_t limit_lo = 0, limit_hi = 0;  // increments, lo <= hi
  bool has_brake = false;
  double increments_per_rad() const;
};

// frame kinds of the fault injector (plant_emulator/faults.py)
enum FrameKind : int {
  K_ANY = 0, K_TPDO1, K_TPDO2, K_EMCY, K_HEARTBEAT, K_SDO_TX, K_FT, K_OTHER,  // sent
  K_NMT, K_SYNC, K_RPDO1, K_FT_CMD, K_SDO_RX, K_MASTER_HEARTBEAT,  // received
  K_NONE,  // a kind no spec names
};
const char* kind_name(FrameKind k);

struct FaultSpec {
  enum Kind { DROP, DELAY, CORRUPT, DRIVE_FAULT, ENCODER_GLITCH, BUS_OFF };
  Kind kind = DROP;
  double at_s = 0.0;
  double duration_s = 1e300;
  FrameKind frame = K_ANY;
  int node = 0;  // 0: any
  double probability = 1.0;
  double latency_s = 0.0;
  int code = 0x1000;
  int64_t offset_inc = 1000;
};

struct Plane {
  double offset = 0.0;  // p0 . n
  Vec3 n = Vec3::UnitZ();
  double k = 2e4, c = 100.0, mu = 0.2;
  bool hole = false;
  Vec3 center = Vec3::Zero();
  double hole_radius = 0.0, chamfer = 0.0, depth = 0.02;
};

struct PlantParams {
  int n = 6;
  double dt = 0.00025;  // a whole number of physics steps per SYNC period
  double sync_period_s = 0.001;
  bool lockstep = false;
  double alpha = 1.0;  // the current loop's step: 1 - exp(-dt / tau)
  // arm (plant_emulator/dynamics.py)
  VecN viscous, tc_pos, tc_neg;  // link side; zero when friction is off
  double v_eps = 0.01;
  VecN q_min, q_max;
  double k_stop = 2e4, c_stop = 200.0;
  BoolN has_brake;
  VecN hold;
  double k_brake = 5e4, c_brake = 500.0;
  VecN q0;
  // drives
  std::vector<DriveParams> drives;
  int heartbeat_producer_ms = 100;
  // F/T sensor
  bool ft_enabled = true;
  bool ft_every_sync = true;  // trigger "sync" (else on the request command)
  double ft_noise_N = 0.05, ft_noise_Nm = 0.002;
  Vec6 ft_offset = Vec6::Zero();
  double ft_cutoff_hz = 0.0;
  uint64_t ft_rng[4] = {0, 0, 0, 1};  // PCG64 state hi, lo, inc hi, lo
  double payload_kg = 0.0;
  Vec3 payload_com_m = Vec3::Zero();
  // environment
  std::vector<Plane> planes;
  double face_radius_m = 0.0;
  // faults
  std::vector<FaultSpec> faults;
  uint64_t fault_seed = 0x5EED;  // the injector's Random seed: abs(plant seed ^ 0x5EED), as in Python
  int truth_every_n_syncs = 1;
  BusTiming timing;
};

// --- telemetry ----------------------------------------------------------------------------------

struct Truth {  // the true state at a SYNC (the debug topic: never on the bus)
  double t_s = 0.0;
  int64_t sync_count = 0;
  VecN q, qd, tau;
  Vec6 f_ext_W = Vec6::Zero();
  int drive_state[kMaxJoints] = {};
  double brake_engaged[kMaxJoints] = {};
};

struct PeriodLoad {
  double t_start_s = 0.0;
  double busy_s = 0.0;
  int64_t frames = 0;
  double feedback_done_s = std::nan("");  // modelled end of the last feedback frame after SYNC
};

struct LoadRecord {
  int64_t sync_count;
  PeriodLoad load;
};

struct SdoRequest {
  uint32_t id;
  uint8_t data[8];
  double t;
};

// --- the parts ----------------------------------------------------------------------------------

struct Drive {
  DriveParams p;
  cia402::State state = cia402::SWITCH_ON_DISABLED;
  int nmt = nmt::PRE_OPERATIONAL;
  int mode = 0, mode_display = 0;
  int rated_torque_mNm = 0, max_torque_permille = 0;
  bool has_pending_cw = false, has_pending_target = false;
  int pending_controlword = 0, pending_target = 0;
  int rpdo_since_sync = 0;
  int controlword = 0, target_permille = 0;
  double torque_cmd_link_Nm = 0.0, torque_link_Nm = 0.0;
  bool saturated = false;
  bool has_last_sync = false;
  double last_sync_s = 0.0;
  int missed_rpdo = 0;
  int heartbeat_consumer_ms = 0, heartbeat_producer_ms = 100;
  bool has_master_heartbeat = false;
  double last_master_heartbeat_s = 0.0;
  int64_t position_inc = 0, encoder_offset_inc = 0;
  bool has_last_sample = false;
  int64_t last_position_inc = 0;
  double last_sample_s = 0.0;
  double velocity_inc_s = 0.0;
  int error_code = 0, error_register = 0;
  int64_t ignored_controlwords = 0, saturated_commands = 0, rpdo_while_not_operational = 0, faults = 0;
  bool tpdo2_enabled = false;

  struct Emcy {
    bool valid = false;
    int node = 0;
    double t_s = 0.0;
    int code = 0, reg = 0;
    cia402::Source source = cia402::SRC_UNKNOWN;
  };

  explicit Drive(const DriveParams& params);
  int statusword() const;
  bool brake_engaged() const;
  double link_Nm_per_permille() const;
  double torque_actual_permille() const;
  void on_rpdo(int cw, int target);
  void write_controlword(int cw);
  bool set_mode(int mode);
  void on_nmt(int state);
  void sample(double q_rad, double t_s);
  Emcy on_sync(double t_s);
  Emcy check_watchdogs(double t_s, double q_rad);
  Emcy fault(int code, int reg, double t_s, cia402::Source source);
  void quick_stop_done(double qd_rad_s);

 private:
  Emcy update_torque_command(double t_s);
};

class Wire {
 public:
  Wire(const BusTiming& timing, int n_drives) : timing_(timing), last_feedback_node_(ids::ft_node(n_drives)) {}
  struct Frame {
    uint32_t id;
    uint8_t len;
    uint8_t data[8];
    double t_end;
  };
  double busy_until_s = -1e300;
  PeriodLoad period;

  double duration(uint32_t id, const uint8_t* data, int len);
  void submit(double t_ready_s, uint32_t id, const uint8_t* data, int len);
  double observe_foreign(bool has_t_end, double t_end_s, uint32_t id, const uint8_t* data, int len);
  bool next_release(double& t);
  void release(double now_s, std::vector<Frame>& out);
  bool idle_at(double t_s);
  PeriodLoad new_period(double t_sync_s);
  const BusTiming& timing() const { return timing_; }

 private:
  struct Entry {
    double ready;
    uint64_t seq;
    uint32_t id;
    double d;
    uint8_t len;
    uint8_t data[8];
  };
  struct ByReady {  // (ready, seq): a min-heap
    bool operator()(const Entry& a, const Entry& b) const {
      return a.ready != b.ready ? a.ready > b.ready : a.seq > b.seq;
    }
  };
  struct ById {  // (id, seq)
    bool operator()(const Entry& a, const Entry& b) const { return a.id != b.id ? a.id > b.id : a.seq > b.seq; }
  };
  struct Slot {
    double start, end;
    Entry e;
  };
  BusTiming timing_;
  int last_feedback_node_;  // the drives' TPDOs and the F/T sensor's (its node follows the last drive's)
  std::priority_queue<Entry, std::vector<Entry>, ByReady> later_;
  std::priority_queue<Entry, std::vector<Entry>, ById> ready_;
  bool has_head_ = false;
  Slot head_{};
  uint64_t seq_ = 0;

  bool next(Slot*& slot);
  void requeue_head();
  bool is_feedback(uint32_t id) const;
};

class FtSensor {
 public:
  FtSensor(const PlantParams& p);
  // one sample of the true wrench on the sensor (sensor frame): counts Fx..Tz, status, sample
  void measure(const Vec6& wrench_S, double dt_s);
  bool command(int cmd);
  int counts[6] = {};
  int status = 0;
  int sample = 0;
  bool biased = false;
  bool sampled = false;

 private:
  Pcg64Normal rng_;
  Vec6 offset_, noise_, bias_ = Vec6::Zero(), last_raw_ = Vec6::Zero(), filtered_ = Vec6::Zero();
  bool has_filtered_ = false, bias_pending_ = false;
  double cutoff_hz_;
};

struct FaultEvent {
  double t_s;
  std::string kind;
  int node;
  std::string frame;
  std::string detail;
};

class FaultInjector {
 public:
  FaultInjector(const std::vector<FaultSpec>& specs, uint64_t seed);
  bool delays() const { return !delay_.empty(); }
  bool outgoing(double t, FrameKind kind, int node, uint8_t* data, int len);  // false: dropped
  bool incoming(double t, FrameKind kind, int node, uint8_t* data, int len);
  double delay_s(double t, FrameKind kind, int node);
  std::vector<const FaultSpec*> due(double t);
  double next_event_s(double t) const;
  int64_t encoder_offset(double t, int node);
  bool bus_off(double t);
  std::vector<FaultEvent> events;  // what happened, in order (the node turns them into events)

 private:
  std::vector<FaultSpec> specs_;
  std::vector<int> frame_, delay_, glitch_;
  std::vector<bool> fired_;
  std::map<int64_t, bool> active_end_;
  PyRandom rng_;
  bool frame_fault(double t, FrameKind kind, int node, uint8_t* data, int len);
  static bool window(const FaultSpec& s, double t) { return s.at_s <= t && t < s.at_s + s.duration_s; }
  static bool matches(const FaultSpec& s, FrameKind kind, int node) {
    return (s.frame == K_ANY || s.frame == kind) && (s.node == 0 || s.node == node);
  }
  void emit(double t, const char* kind, int node, const char* frame, const std::string& detail);
};

// --- the node -----------------------------------------------------------------------------------

class Plant {
 public:
  Plant(const PlantParams& params, const RobotModel& arm);

  void boot();
  // one received frame at physics time t (never throws for bad input: counted)
  void handle(const CanFrame& frame, double t);
  // integrate the arm in fixed steps up to t_target_s
  void advance(double t_target_s);
  // the SYNC work after the first frame is out: the F/T sample (state at SYNC)
  void after_sync();
  // frames whose last bit has left the wire by now_s, in wire order (faults applied)
  void release(double now_s, std::vector<CanFrame>& out);
  // lockstep: the answer note of the last SYNC on the wire (can.hpp), of the first `sent` frames
  // of the last release()
  AnswerNote answer_note(const std::vector<CanFrame>& released, size_t sent) const;
  bool next_release(double& t) { return wire_.next_release(t); }
  // work without a deadline: the ground truth, once none of our frames is on the wire at now_s
  void background(double now_s);
  void count_sent(int sent, int failed) {
    inc(TX_FRAMES, sent);
    if (failed) inc(TX_ERRORS, failed);
  }

  // SDO: requests waiting for the Python object dictionaries, their answers, and what an SDO
  // write or read needs of the drives and the sensor
  std::deque<SdoRequest> sdo_requests;
  void submit(double t, uint32_t id, const uint8_t* data, int len);
  void after_sdo(bool ok);  // the request was served (ok: no protocol error)
  bool drive_get(int j, const std::string& field, double& value) const;
  bool drive_set(int j, const std::string& field, double value);  // false: refused
  bool ft_command(int cmd);
  bool ft_every_sync() const { return p_.ft_every_sync; }
  // the sensor's TPDO1 transmission type (0x1800:2): 1, a sample at every SYNC; 254, on request
  void set_ft_every_sync(bool every_sync) { p_.ft_every_sync = every_sync; }
  int ft_heartbeat_ms() const { return p_.heartbeat_producer_ms; }  // the sensor's 0x1017
  void set_ft_heartbeat_ms(int ms) { p_.heartbeat_producer_ms = ms; heartbeat_due_s_ = -1e300; }

  // telemetry taken by the runner / Python (each drained by its reader)
  std::vector<Truth> truths;
  std::vector<LoadRecord> loads;
  std::vector<std::string> events;  // JSON objects (the "fields" of opspace.event/1)

  // state
  double t() const { return t_; }
  int64_t sync_count() const { return sync_count_; }
  const std::vector<Drive>& drives() const { return drives_; }
  const FtSensor& ft() const { return ft_; }
  int ft_nmt() const { return ft_nmt_; }
  const VecN& q() const { return q_; }
  const VecN& qd() const { return qd_; }
  const VecN& tau_motor() const { return tau_; }
  const Vec6& f_ext_W() const { return f_ext_W_; }
  const Vec6& wrench_S() const { return wrench_S_; }
  const std::vector<int>& node_ids() const { return node_ids_; }
  std::map<std::string, int64_t> counters() const;  // the ones counted, by name
  int64_t faults_injected() const { return faults_injected_; }
  int64_t emcy_sent() const { return emcy_sent_; }
  Truth truth() const;
  double energy_J();  // kinetic (rotor inertia included) + gravitational + hard-stop springs

 private:
  PlantParams p_;
  RobotModel arm_;
  int n_;
  int ft_node_;
  int tool_frame_ = -1, ft_frame_ = -1;
  std::vector<Drive> drives_;
  FtSensor ft_;
  int ft_nmt_ = nmt::PRE_OPERATIONAL;
  FaultInjector faults_;
  Wire wire_;
  // every received frame in exactly one of rx_<kind>, rx_malformed, rx_not_for_us, rx_dropped_injected
  enum Counter {
    RX_FRAMES, RX_NOT_FOR_US, RX_DROPPED_INJECTED, RX_MALFORMED, RX_NMT, RX_SYNC, RX_RPDO1, RX_FT_CMD, RX_SDO_RX,
    RX_MASTER_HEARTBEAT, SDO_PROTOCOL_ERRORS, FT_COMMANDS, FT_COMMANDS_UNKNOWN, EMCY_SENT, FAULTS_INJECTED,
    TX_DELAYED_INJECTED, TX_LOST_BUS_OFF, TX_DROPPED_INJECTED, TX_FRAMES, TX_ERRORS, N_COUNTERS
  };
  int64_t counters_[N_COUNTERS] = {};
  bool counted_[N_COUNTERS] = {};
  std::vector<int> node_ids_;
  int64_t faults_injected_ = 0, emcy_sent_ = 0;
  size_t fault_events_seen_ = 0;
  // the arm's true state
  double t_ = 0.0;
  VecN q_, qd_, brake_anchor_, tau_;
  BoolN brake_engaged_;
  bool any_brake_engaged_ = false;
  Vec6 f_ext_W_ = Vec6::Zero(), wrench_S_ = Vec6::Zero();
  double clearance_m_ = 0.0, travel_m_per_rad_s_ = 0.0;
  // the drives' states mirrored for the step loop (refresh_drives)
  std::vector<int> states_;
  BoolN enabled_, quick_stop_, power_off_;
  bool any_quick_stop_ = false, any_power_off_ = false;
  VecN cmd_, peak_, qs_damping_, inc_per_rad_;
  bool limit_check_ = false;
  VecN limit_lo_, limit_hi_, inside_mid_, inside_half_;
  double next_event_s_ = 1e300;
  double heartbeat_due_s_ = -1e300, consumer_trip_s_ = -1e300;
  std::map<int, double> next_heartbeat_s_;
  int64_t sync_count_ = 0;  // the SYNCs the nodes took
  // the SYNCs on the wire, taken or not (a dropped one, bus-off): ground truth and bus load are
  // told by it, as the master counts its cycles
  int64_t wire_syncs_ = 0, last_sync_wire_ = 0;
  bool has_last_sync_ = false;
  double last_sync_s_ = 0.0;
  bool bus_off_ = false;
  // a CAN FD controller takes classic frames too, and the nodes answer in the kind of the
  // master's last frame (a classic-CAN master on an FD bus gets classic answers)
  bool answer_fd_ = true;
  bool has_pending_truth_ = false;
  Truth pending_truth_;
  bool has_pending_ft_ = false;
  double pending_ft_t_ = 0.0, pending_ft_dt_ = 0.0;
  VecN pending_ft_q_;
  Vec6 pending_ft_f_ = Vec6::Zero();
  std::vector<Wire::Frame> released_;  // reused by release()
  std::vector<double> released_at_;  // when each frame of the last release() leaves the wire
  std::vector<std::string> internal_reported_;

  void inc(Counter c, int64_t by = 1) {
    counters_[c] += by;
    counted_[c] = true;
  }
  FrameKind classify(uint32_t id) const;
  FrameKind tx_kind(uint32_t id) const;
  bool dispatch(FrameKind kind, const CanFrame& f, double t);  // false: malformed
  void nmt_command(int command, int node, double t);
  int nmt_state(int node) const;
  void on_sync(double t);
  void ft_sample(double t, double dt, const VecN& q, const Vec6& f_ext);
  Vec6 sensor_wrench(const VecN& q, const Vec6& f_ext_W);
  void queue(double t, uint32_t id, const uint8_t* data, int len);
  void send_emcy(const Drive::Emcy& rec);
  void fault_drive(int node, int code, cia402::Source source);
  void take_fault_events();
  void refresh_commands();
  void refresh_drives();
  void refresh_limits();  // the drives' position limits (0x607D) into the stepping's box
  void set_brakes(const BoolN& engaged);
  void timed_events(double t);
  void watchdog(double t);
  void heartbeat_consumers(double t);
  void heartbeats(double t);
  void contact_step();
  Vec6 contact_wrench(const ToolMotion& m) const;
  void step(double dt, bool inside);
};

// the JSON text of a float as Python's json.dumps writes it (repr: the shortest round trip)
std::string json_number(double v);

}  // namespace opspace::plant
