// The servo level's cycle: the CiA 402 master's cyclic I/O (the hardware), the controller (modes,
// tasks, the laws, the safety rules) and the schedule of one cycle (same-cycle or pipelined),
// as docs/controller.md declares them (the Python servo loop it replaced is in the history before
// commit ef5e023; its pure parts remain as the test oracle, tests/oracles/servo).
//
// The core does no Python: what it needs of the outside comes through ServoLink - the parameter
// level's coefficients, the planner (scenario and live tasks), and where records and events go.
// The servo process (controller/servo/process.py) implements it with queues served by Python
// threads; the in-process lockstep (lockstep.cpp) with the parameter level and the emulator in
// the same thread.
#pragma once

#include <algorithm>
#include <atomic>
#include <map>
#include <memory>
#include <string>
#include <utility>
#include <vector>

#include "opspace/can.hpp"
#include "opspace/cia402.hpp"
#include "opspace/servo_law.hpp"

namespace opspace::servo {

enum class Mode { WAIT_COEFFS = 0, ENABLING, SETTLING, RUNNING, SAFE_HOLD, STOPPING, DONE, FAULT };
const char* mode_name(Mode m);

// --- the bus the master talks on ------------------------------------------------------------------

class FrameBus {
 public:
  virtual ~FrameBus() = default;
  // the next frame, waiting up to timeout_s (< 0: without limit); false on timeout
  virtual bool recv(CanFrame& out, double timeout_s) = 0;
  virtual int send(const CanFrame* frames, int n) = 0;
  // the clock the bus stamps received frames with (t_wall), read just before a SYNC goes out
  virtual double wall_now() = 0;
  // an in-memory bus: nothing waits to arrive when it is empty (every answer is in at once)
  virtual bool instant() const { return false; }
  // lockstep: whether the emulator's answer notes come (can.hpp), and the oldest that came
  virtual bool has_notes() const { return false; }
  virtual bool take_note(AnswerNote&) { return false; }
  virtual bool wait_note(double) { return false; }  // until one is there to take, reading no frame
};

struct DriveInfo {
  int node = 1;
  double inc_per_rad = 1.0;      // position actual value increments per link radian (signed)
  double Nm_per_permille = 1.0;  // link torque per per mille of target torque (signed)
  double torque_limit_Nm = 1.0;  // link-side peak torque
  int heartbeat_ms = 0;          // its producer time 0x1017 (0: none)
};

// what arrived after one SYNC (buffers reused every cycle)
struct Feedback {
  int n = 0;
  VecN position_inc, velocity_inc_s;
  IntN statusword;
  BoolN got_position, got_velocity;
  bool has_wrench = false;  // the sensor's last whole sample (persists until a newer one)
  int64_t wrench_seq = 0;   // how many have completed
  int wrench_a[4] = {}, wrench_b[4] = {};
  bool has_wrench_a_pending = false;
  int wrench_a_pending[4] = {};
  bool got_wrench = false;
  bool sample_after_sync = false;  // one completed from this SYNC's frames
  int answer_frames = 0;           // PDOs taken since this SYNC (not late; AnswerNote::counted)
  bool answer_closed = false;      // lockstep: what did not come is lost (the sample came before a
                                   // drive's frame, or the emulator's note says so)
  struct Emcy {
    int node, code, reg;
    uint8_t manufacturer[5];
  };
  std::vector<Emcy> emcy;
  std::vector<std::pair<int, int>> heartbeats;  // (node, NMT state) heard this cycle
  double last_frame_s = std::nan("");
  VecN late_position_inc;
  IntN late_statusword;
  BoolN got_late;
  int late_frames = 0;

  void init(int n_drives);
  void reset();
};

// the master's cyclic side: SYNC, RPDOs out, TPDOs / F/T / EMCY / heartbeats in (the SDO
// configuration stays with python canopen, before the cycles)
class Master {
 public:
  Master() = default;
  void init(FrameBus* bus, bool fd, const std::vector<DriveInfo>& drives, bool host_clock_timestamps,
            bool use_drive_velocity, bool ft_every_sync);
  double send_sync(bool with_commands);  // returns the monotonic time just after
  void send_heartbeat();
  void stage_commands(const IntN& controlwords, const VecN& torque_permille);
  void send_commands();
  bool collect(Feedback& fb, bool has_deadline, double deadline_s, double stall_s, bool has_grace, double ft_grace_s,
               bool sample_closes_answer, const BoolN* expect);
  // real time on a bus that stamps frames on this host's clock, when the answer is needed only by
  // the next cycle (pipelined): one wake-up at the deadline takes every frame that came, each told
  // by its stamp - before this SYNC: the last one's (late); after the deadline: carried to the
  // next drain as late, as if still in the socket. Returns whether every drive's sample is in;
  // woke_s: when the wait ended.
  bool collect_at(Feedback& fb, double deadline_s, double& woke_s);
  void drain(Feedback& fb);
  bool has_notes() const { return bus_ && bus_->has_notes(); }  // lockstep: the emulator says what it sent
  bool host_clock_timestamps = false;
  bool ft_every_sync = false;
  int64_t cycle = 0;  // SYNCs sent
  std::map<int, int64_t> heartbeat_seen;  // node -> the SYNC count when last heard
  std::vector<std::pair<std::string, int64_t>> counters;  // in the order first counted

 private:
  FrameBus* bus_ = nullptr;
  bool fd_ = false, use_drive_velocity_ = false;
  int n_ = 0;
  double t_sync_wall_ = 1e300, t_sync_mono_ = 0.0;  // one reading of both clocks as the SYNC went out
  std::vector<CanFrame> sync_and_rpdo_;  // SYNC first, as on a wire where its COB-ID wins
  std::vector<CanFrame> carried_;        // stamped after collect_at's deadline: the next drain's
  AnswerNote note_;                      // lockstep: the emulator's account of this SYNC's answer
  bool have_note_ = false;
  bool all_in(const Feedback& fb, const BoolN* expect, bool& expected_in) const;
  void take_notes();
  bool collect_noted(Feedback& fb, double stall_end);
  bool noted_in(const Feedback& fb) const;  // as many frames taken as the note says were sent
  // arrival_s: when the frame came, on the monotonic clock (the feedback latency's end)
  void on_frame(const CanFrame& f, Feedback& fb, bool late, double arrival_s);
  void count(const char* key);
};

// --- configuration --------------------------------------------------------------------------------

struct ServoParams {
  int n = 6;
  double period_s = 0.001;
  bool lockstep = false;
  int params_every = 10;       // cycles between coefficient evaluations
  int coefficient_delay = 8;   // lockstep: coefficients of cycle k are used from k + d
  bool has_scenario = false;
  double duration_s = -1.0;    // live mode: stop after this long (< 0: until a stop request)
  Gains gains;
  double feedback_timeout_fraction = 0.85, pipelined_lead_fraction = 0.25;
  double feedback_loss_fault_s = 0.04, coefficient_max_age_s = 0.1, start_timeout_s = 30.0,
         lockstep_stall_timeout_s = 20.0;
  double velocity_filter_hz = 50.0;
  bool observer_model_acceleration = true, second_order = false, use_drive_velocity = false, pipelined = false;
  int friction_mode = 1;  // 0 off, 1 desired, 2 measured
  int heartbeat_period_ms = 50;
  double drive_heartbeat_timeout_periods = 3.0;
  double safe_hold_kp = 100.0, safe_hold_kv = 20.0, stop_timeout_s = 1.0;
  double max_joint_speed_rad_s = 10.0, max_following_error_m = 0.05;
  int glitch_fault_samples = 3;  // implausible samples of a joint (or the sensor) in a row that fault
  double ft_range_N = 500.0, ft_range_Nm = 25.0;  // the F/T sensor's range: a sample beyond it is implausible
  int settle_cycles = 20;
  double enable_timeout_s = 2.0;
  double integral_limit_m_s2 = 10.0, integral_limit_rad_s2 = 50.0;  // |ki * integral| at most, per axis
  double force_integral_limit_N = 10.0, moment_integral_limit_Nm = 0.5, max_align_speed_rad_s = 0.5,
         max_align_angle_deg = 10.0, max_comply_speed_m_s = 0.02, max_comply_m = 0.01, contact_loss_s = 0.05,
         ft_silence_fault_s = 0.02;
  VecN joint_pd_kp, joint_pd_kd;
  FrictionModel friction;
  std::vector<DriveInfo> drives;
  bool ft_present = false, ft_every_sync = false;
  bool has_sensor_placement = false;  // the F/T sensor's axes and origin in the tool frame
  Mat3 R_TS = Mat3::Identity();
  Vec3 p_TS = Vec3::Zero();
  Vec3 gravity_W = Vec3(0.0, 0.0, -9.81);  // the controller's model's
  double max_payload_kg = 10.0;            // an identification that finds more faults
  bool fd = false, host_clock_timestamps = false;
  std::map<int, std::string> emcy_names;  // the DBC's value table of the EMCY error code
  int max_segments = 4096;
};

// --- what the core needs of the outside ---------------------------------------------------------

struct JointState {
  int64_t seq = 0, cycle = 0;
  double t_s = 0;
  VecN q, qd, tau;
  // the payload the servo identified (identify_payload), for the parameter level's model:
  // payload_seq 0 = none yet (the configured model stands), then one more per identification
  int64_t payload_seq = 0;
  double payload_kg = 0;
  Vec3 payload_com_T = Vec3::Zero();  // in the tool frame
};

struct TimingRecord {
  int64_t cycle;
  double scheduled_s, woke_s, period_s, compute_s, cpu_s, feedback_latency_s, command_latency_s, coeff_age_s;
  bool missed;
};

struct TaskRecord {
  int64_t cycle;
  double t_s;
  int segment, mode;
  Vec3 p_des, r_des, p, ori_err;
  VecN q, tau;
  bool saturated;
  double coeff_age_cycles;
  Vec6 wrench_S;
  Vec3 f_des_W;
  int force_phase;
};

struct LiveSnapshot {  // what a live task is planned from (the moment the core polls)
  Mode mode;
  VecN q;
  int n_segments = 0, index = 0;
  bool pending = false;
  int last = -1;
  Vec3 p0;
  Mat3 R0;
};

struct LiveJob {  // a live task planned: its segment, or why not
  std::string reply_id_json = "null";  // the message's "id", as JSON
  bool replace = false;
  bool has_segment = false;
  Segment segment;
  std::string error;
};

class ServoLink {
 public:
  virtual ~ServoLink() = default;
  // coefficients
  virtual void publish_joint_state(const JointState& js) = 0;
  virtual bool wait_coefficients(int64_t cycle, double timeout_s, std::shared_ptr<const Coefficients>& out) = 0;
  // real time: the newest set, if newer than t_eval (its evaluation time, monotonic)
  virtual bool latest_coefficients(double t_eval, double& t_out, std::shared_ptr<const Coefficients>& out) = 0;
  // the scenario's plan from the pose and configuration where the arm is; take_plan waits in lockstep
  virtual void request_plan(const Vec3& p, const Mat3& R, const VecN& q) = 0;
  virtual bool take_plan(bool wait, bool& rejected, std::string& message, std::vector<Segment>& segments) = 0;
  // live tasks: a message waits; the core polls with its snapshot; the job comes back planned
  virtual bool live_waiting() = 0;
  virtual void live_poll(const LiveSnapshot& snap) = 0;
  virtual bool take_live(bool wait, LiveJob& job) = 0;
  // telemetry
  virtual void timing(const TimingRecord& r) = 0;
  virtual void task(const TaskRecord& r) = 0;
  virtual void event(const std::string& type, int64_t cycle, double t_s, const std::string& fields_json) = 0;
  virtual void before_blocking() {}
};

// --- the core ---------------------------------------------------------------------------------

class ServoCore {
 public:
  ServoCore(const ServoParams& p, FrameBus* bus, ServoLink* link);

  // one cycle: read, update, SYNC, write. t_sched is its SYNC deadline, woke when it started
  // (monotonic; lockstep: the virtual time of both, the loop passes the monotonic now)
  Mode step(double t_sched, double woke);
  void finish();  // the last cycle's pending record
  std::atomic<bool> stop_requested{false};
  Mode mode = Mode::WAIT_COEFFS;
  int64_t k = 0;
  double t0 = 0.0;     // when the loop began (monotonic)
  double t_end = 0.0;  // when it ended (finish())
  double lead_s = 0.0;
  // when the last collect_at's wait for its deadline ended (NaN: none since taken): the next
  // pipelined cycle starts at that deadline, so the schedule's wake-up for it is this one
  double deadline_woke_s = std::nan("");
  int fault_cycles = 0;
  bool drives_safe() const;

  // results
  bool ok = true;
  std::vector<std::pair<int64_t, std::string>> faults;
  std::vector<std::string> rejections;
  // the counters of servo-result.json, in its order
  enum Counter { C_CYCLES, C_DEADLINE_MISSES, C_FEEDBACK_INCOMPLETE, C_LATE_FEEDBACK_FRAMES, C_TORQUE_SATURATED, C_STALE_FEEDBACK_TORQUE, C_SAFE_HOLD_CYCLES, C_COEFFICIENTS_USED, C_SKIPPED_CYCLES, C_SAME_CYCLE_AFTER_GAP, C_CONTACTS_MADE, C_CONTACTS_LOST, C_FT_STALE_CYCLES, C_OTHER_NODE_EMCY, C_REJECTED_SAMPLES, C_REJECTED_WRENCHES, N_COUNTERS };
  static const char* counter_name(int c);
  int64_t counters[N_COUNTERS] = {};
  int64_t& counter(Counter c) { return counters[c]; }
  const Master& master() const { return master_; }
  const TaskSequence& sequence() const { return seq_; }
  std::vector<double> used_latency_s;  // real time: each coefficient set's age when taken in
  // each cycle's time per phase (drain, estimate, law, ahead, sync, send, overlapped, collect)
  // and its CPU time, in a window of the last cycles, and the slowest
  static constexpr int kPhases = 8;
  static constexpr int kWindow = 8192;
  std::vector<double> phase_window;  // kWindow x (kPhases + 1), row-major, the cycles' s
  int64_t phase_cycles = 0;
  struct Slow {
    double total;
    int64_t cycle;
    double phases[kPhases];
    double cpu;
  };
  std::vector<Slow> slowest;
  double last_cpu_s = std::nan("");

 private:
  ServoParams p_;
  ServoLink* link_;
  Master master_;
  Feedback fb_;
  JointObserver observer_;
  OperationalEstimator op_;
  TaskSequence seq_;
  int n_;
  // modes and their state
  VecN hold_q_;
  bool has_hold_q_ = false;
  Mode safe_from_ = Mode::RUNNING;
  int enable_cycles_ = 0;
  std::map<int, int> fault_resets_;
  bool has_hold_ref_ = false;
  Reference hold_ref_;
  VecN tau_, tau_hist0_, tau_hist1_;  // commands of cycles k-2, k-1
  IntN cw_;
  int settle_ = 0, stop_cycles_ = 0, shutdown_cycles_ = 0;
  std::vector<cia402::State> drive_states_;  // after a fault, for drives_safe()
  IntN feedback_missing_;
  IntN rejected_in_row_;  // each joint's implausible samples in a row (screen_samples)
  int ft_rejected_in_row_ = 0;
  std::vector<std::pair<int, int>> emcy_said_;
  std::map<int, int> heartbeat_ms_;
  // coefficients
  std::shared_ptr<const Coefficients> coeffs_;
  LawTerms terms_;
  int64_t coeff_cycle_ = -1;
  double coeff_t_ = std::nan("");
  // state
  VecN q_, qd_;
  VecP qq_;
  VecN q2_;
  bool has_pose_ = false;
  Vec3 pose_p_;
  Mat3 pose_R_;
  bool has_ori_err_ = false;
  Vec3 ori_err_;
  bool has_ref_now_ = false;
  Reference ref_now_;
  bool saturated_ = false;
  Vec6 wrench_S_;
  // the sensor's sample the last sense() took (decoded once, when a record or a force task asks)
  bool has_frames_ = false;
  int frames_a_[4] = {}, frames_b_[4] = {};
  int64_t frames_seq_ = -1, decoded_seq_ = -1;
  int ft_status_ = 0, ft_silent_cycles_ = 0;
  // the operational-space integral term: of the position and orientation errors in motion tasks
  Vec3 integral_p_ = Vec3::Zero(), integral_r_ = Vec3::Zero();
  // payload identification: the estimator of the identify_payload segment running, what the
  // last one found (the sensor's wrench less it is the contact's)
  PayloadEstimator payload_est_;
  int64_t identify_uid_ = -1, identify_sample_seq_ = -1;
  int64_t payload_seq_ = 0;
  PayloadEstimate payload_;
  Vec3 payload_com_T_ = Vec3::Zero();
  std::unique_ptr<ForceControl> force_;
  int64_t force_uid_ = -1;
  bool has_force_cmd_ = false;
  ForceCommand force_cmd_;
  ForceGains force_gains_;
  VecN inc_per_rad_, nm_per_permille_, torque_limit_;
  bool has_next_accel_ = false;
  VecN next_accel_;
  bool has_pending_record_ = false;
  TimingRecord pending_timing_{};
  int64_t pending_cycle_ = 0;
  double last_woke_ = std::nan("");
  bool pipelined_ = false;
  BoolN unsampled_, late_taken_;
  std::vector<int> statusword_key_;
  std::vector<cia402::State> states_;
  BoolN driven_;
  double last_sync_ = std::nan(""), dt_ = 0.0, last_law_t_ = std::nan(""), law_dt_ = 0.0;
  int64_t loss_fault_cycles_ = 1;
  bool planner_requested_ = false, planner_done_ = false;
  bool live_in_flight_ = false;
  int64_t next_uid_ = 1;
  // phases
  double phase_now_[kPhases] = {};
  double t_mark_ = 0.0, cpu_start_ = 0.0;

  void phases_start();
  void mark(int phase);
  void phases_end(int64_t cycle);
  void event(const std::string& type, const std::string& fields_json = "");
  void fault(const std::string& why);
  double since(double t_last, double t) const;
  void sync(bool with_commands, double& t_sync);
  bool collect(bool has_deadline, double deadline);
  bool collect_at(double deadline);  // pipelined, real time, frames stamped on this host: Master::collect_at
  void sleep_until(double t_sync_due);
  void check_encoders(bool on_time);
  bool screen_samples(const VecN& q_meas);
  bool wrench_plausible(const int a[4], const int b[4]) const;  // not flagged, within the range
  bool acting() const;
  bool take_late(VecN& late_q, BoolN& late);
  void set_state(const VecN& q, const VecN& qd);
  void sense(bool complete, const VecN* late_q, const BoolN* late, bool for_next_cycle);
  void act(int64_t k);
  void stage();
  void written();
  void publish_joint_state(double t_s);
  void overlapped();
  bool model_acceleration_now(VecN& out);
  void decode_wrench();
  void select_coefficients();
  void use(std::shared_ptr<const Coefficients> c, int64_t cycle, double t_eval);
  void estimated_pose(Vec3& p, Mat3& R);
  double coefficient_age_s() const;
  void handle_tasks();
  void join_live(const LiveJob& job);
  void update();
  void segment_started();
  VecN running();
  VecN friction_ff(const VecN& qd_desired) const;
  VecN force_law(const Segment& seg, const Reference& ref, const Gains& gains, const VecN* null_accel);
  void integral_term(const Vec3& e_p, int m, const Gains& gains, bool force_task, Vec6& f_m);
  void identify(const Segment& seg, double t);  // a new sensor sample in a measured stay
  bool identified(const Segment& seg);          // at the segment's end: false if it faulted
  Vec6 contact_wrench_S(const Mat3& R_WS) const;  // the sensed wrench less the identified payload
  VecN opspace(const Reference& ref, int m, const Gains& gains, const VecN* null_accel, const ForceCommand* force);
  void enter_stopping();
  void fault_outputs();
  void record(const TimingRecord& t, int64_t k);
  void write_task_record(int64_t k, double t_sync, double age);
  std::string describe_emcy(int code, int reg, const uint8_t manufacturer[5]) const;
  bool take_plan(bool wait);  // the scenario's plan, if the planner answered (lockstep: waits for it)
};

// pipelined: may the torque of a SYNC gap_s after the last one come from the observer's
// prediction across that gap? A skipped deadline or two is a short extrapolation with the known
// applied torque; after a stall (an 80 ms one at 250 Hz ended in a 52 mm following error) the
// cycle waits for its own samples instead. Not for a single skip: at 1 kHz that wait for the
// feedback wire made nearly every cycle after a skip miss its deadline.
inline bool predict_across(double gap_s, double period_s) {
  return gap_s <= std::max(1.5 * period_s, 0.010);
}

// Python's repr of a float (f"{x}"): the shortest round trip
std::string py_repr(double v);

}  // namespace opspace::servo
