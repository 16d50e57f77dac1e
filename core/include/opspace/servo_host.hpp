// The servo process's core: ServoCore in its own thread on the bus's sockets, and the queues
// through which Python serves it (controller/servo/process.py): coefficient sets in, joint states,
// records and events out, the planner's answers to the core's requests. The loop thread never
// waits on Python in real time; in lockstep it waits where the Python servo waited too - for the
// coefficients of cycle k - d, for the scenario's plan, for a live task being planned.
//
// Real time: absolute SYNC deadlines; an overrun into less than half the next period starts
// that cycle at once (its SYNC late), a longer one skips deadlines, never bursting SYNCs.
// Lockstep: one cycle per answer of the emulator, virtual time.
#pragma once

#include <atomic>
#include <condition_variable>
#include <deque>
#include <map>
#include <memory>
#include <mutex>
#include <thread>

#include "opspace/io.hpp"
#include "opspace/plant_host.hpp"
#include "opspace/servo.hpp"

namespace opspace::servo {

// the servo's FrameBus on the sockets of a bus the factory opened
class SocketBus : public FrameBus {
 public:
  explicit SocketBus(const FdBusConfig& cfg) : bus_(cfg) {}
  bool recv(CanFrame& out, double timeout_s) override { return bus_.recv(out, timeout_s); }
  int send(const CanFrame* frames, int n) override { return bus_.send(frames, n); }
  double wall_now() override { return wall_s(); }
  bool has_notes() const override { return bus_.has_notes(); }
  bool take_note(AnswerNote& n) override { return bus_.take_note(n); }
  bool wait_note(double timeout_s) override { return bus_.wait_note(timeout_s); }
  FdBus& fd_bus() { return bus_; }

 private:
  FdBus bus_;
};

// ServoLink served by Python threads (every method but the core's is called from Python)
class QueueLink : public ServoLink {
 public:
  explicit QueueLink(int n) : n_(n) {}
  enum Wake { EVENTS = 1, JOINT_STATE = 2, PLAN = 4, LIVE = 8, RECORDS = 16, ENDED = 32 };

  // --- the core's side
  void publish_joint_state(const JointState& js) override;
  bool wait_coefficients(int64_t cycle, double timeout_s, std::shared_ptr<const Coefficients>& out) override;
  bool latest_coefficients(double t_eval, double& t_out, std::shared_ptr<const Coefficients>& out) override;
  void request_plan(const Vec3& p, const Mat3& R, const VecN& q) override;
  bool take_plan(bool wait, bool& rejected, std::string& message, std::vector<Segment>& segments) override;
  bool live_waiting() override { return live_waiting_.load(); }
  void live_poll(const LiveSnapshot& snap) override;
  bool take_live(bool wait, LiveJob& job) override;
  void timing(const TimingRecord& r) override;
  void task(const TaskRecord& r) override;
  void event(const std::string& type, int64_t cycle, double t_s, const std::string& fields_json) override;

  // --- Python's side
  int wait(double timeout_s);  // what there is to do (Wake flags)
  void offer_coefficients(int64_t cycle, double t_eval, std::shared_ptr<const Coefficients> c, bool lockstep);
  void deliver_plan(bool rejected, const std::string& message, std::vector<Segment> segments);
  void set_live_waiting(bool v) { live_waiting_ = v; }
  void deliver_live(const LiveJob& job);
  bool take_plan_request(Vec3& p, Mat3& R, VecN& q);
  bool take_live_request(LiveSnapshot& snap);
  void take(std::vector<JointState>& js, std::vector<TimingRecord>& timing, std::vector<TaskRecord>& tasks,
            std::vector<std::tuple<std::string, int64_t, double, std::string>>& events);
  void ended();
  // what the inbox holds: the newest set's evaluation time, and the cycles kept (lockstep)
  void held(double& latest_t, std::vector<int64_t>& cycles);
  void stop_waiting();  // the run is stopping: no wait for Python any more
  int64_t dropped_records = 0;
  size_t record_capacity = 200000;  // real time: records held at most (a reader too slow drops them)
  bool lockstep = false;

 private:
  int n_;
  std::mutex m_;
  std::condition_variable cv_, core_cv_;
  int pending_ = 0;
  bool stopping_ = false;
  std::vector<JointState> js_;
  std::vector<TimingRecord> timing_;
  std::vector<TaskRecord> tasks_;
  std::vector<std::tuple<std::string, int64_t, double, std::string>> events_;
  std::map<int64_t, std::shared_ptr<const Coefficients>> by_cycle_;
  std::shared_ptr<const Coefficients> latest_;
  double latest_t_ = std::nan("");
  bool plan_requested_ = false, plan_ready_ = false, plan_rejected_ = false;
  Vec3 plan_p_;
  Mat3 plan_R_;
  VecN plan_q_;
  std::string plan_message_;
  std::vector<Segment> plan_segments_;
  std::atomic<bool> live_waiting_{false};
  bool live_requested_ = false;
  LiveSnapshot live_snap_;
  std::deque<LiveJob> live_jobs_;
  void notify(int what);
};

struct ServoRunOptions {
  bool lockstep = false;
  double fault_exit_s = 2.0;  // the loop ends this long after a fault even if a drive never reports
  double late_start_fraction = 0.5;
};

class ServoHost {
 public:
  ServoHost(const ServoParams& params, const FdBusConfig& bus);
  ~ServoHost();
  QueueLink link;
  ServoCore& core() { return *core_; }
  void start(const ServoRunOptions& opt);
  void request_stop() { core_->stop_requested = true; }
  void join();
  bool running() const { return running_.load(); }
  long native_id() const { return tid_.load(); }
  std::string error() const { return error_; }
  double voluntary_switches = 0, involuntary_switches = 0;  // per cycle, over the run

 private:
  ServoParams params_;
  std::unique_ptr<SocketBus> bus_;
  std::unique_ptr<ServoCore> core_;
  std::thread thread_;
  std::atomic<bool> running_{false};
  std::atomic<long> tid_{0};
  std::string error_;
  ServoRunOptions opt_;
  void run();
  void lockstep_loop();
  void realtime_loop();
};

}  // namespace opspace::servo
