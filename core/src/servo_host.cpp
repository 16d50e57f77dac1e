#include "opspace/servo_host.hpp"

#include <sys/resource.h>
#include <sys/syscall.h>
#include <unistd.h>

#include <cmath>

namespace opspace::servo {

// --- QueueLink: the core's side -----------------------------------------------------------------

void QueueLink::notify(int what) {
  {
    std::lock_guard<std::mutex> g(m_);
    pending_ |= what;
  }
  cv_.notify_all();
}

void QueueLink::publish_joint_state(const JointState& js) {
  {
    std::lock_guard<std::mutex> g(m_);
    js_.push_back(js);
    pending_ |= JOINT_STATE;
  }
  cv_.notify_all();
}

bool QueueLink::wait_coefficients(int64_t cycle, double timeout_s, std::shared_ptr<const Coefficients>& out) {
  std::unique_lock<std::mutex> g(m_);
  core_cv_.wait_for(g, std::chrono::duration<double>(timeout_s),
                    [&] { return stopping_ || by_cycle_.count(cycle) > 0; });
  auto it = by_cycle_.find(cycle);
  const bool found = it != by_cycle_.end();
  if (found) out = it->second;
  by_cycle_.erase(by_cycle_.begin(), by_cycle_.lower_bound(cycle));  // the older are of no use any more
  return found;
}

bool QueueLink::latest_coefficients(double t_eval, double& t_out, std::shared_ptr<const Coefficients>& out) {
  std::lock_guard<std::mutex> g(m_);
  if (!latest_ || latest_t_ == t_eval) return false;
  t_out = latest_t_;
  out = latest_;
  return true;
}

void QueueLink::request_plan(const Vec3& p, const Mat3& R, const VecN& q) {
  {
    std::lock_guard<std::mutex> g(m_);
    plan_requested_ = true;
    plan_ready_ = false;
    plan_p_ = p;
    plan_R_ = R;
    plan_q_ = q;
    pending_ |= PLAN;
  }
  cv_.notify_all();
}

bool QueueLink::take_plan(bool wait, bool& rejected, std::string& message, std::vector<Segment>& segments) {
  std::unique_lock<std::mutex> g(m_);
  if (wait) core_cv_.wait(g, [&] { return plan_ready_ || stopping_; });
  if (!plan_ready_) return false;
  plan_ready_ = false;
  rejected = plan_rejected_;
  message = plan_message_;
  segments = std::move(plan_segments_);
  return true;
}

void QueueLink::live_poll(const LiveSnapshot& snap) {
  {
    std::lock_guard<std::mutex> g(m_);
    live_requested_ = true;
    live_snap_ = snap;
    pending_ |= LIVE;
  }
  cv_.notify_all();
}

bool QueueLink::take_live(bool wait, LiveJob& job) {
  std::unique_lock<std::mutex> g(m_);
  if (wait) core_cv_.wait(g, [&] { return !live_jobs_.empty() || stopping_; });
  if (live_jobs_.empty()) return false;
  job = live_jobs_.front();
  live_jobs_.pop_front();
  return true;
}

void QueueLink::timing(const TimingRecord& r) {
  std::lock_guard<std::mutex> g(m_);
  if (!lockstep && timing_.size() >= record_capacity) {
    ++dropped_records;
    return;
  }
  timing_.push_back(r);
  if (timing_.size() % 50 == 0) {
    pending_ |= RECORDS;
    cv_.notify_all();
  }
}

void QueueLink::task(const TaskRecord& r) {
  std::lock_guard<std::mutex> g(m_);
  if (!lockstep && tasks_.size() >= record_capacity) {
    ++dropped_records;
    return;
  }
  tasks_.push_back(r);
}

void QueueLink::event(const std::string& type, int64_t cycle, double t_s, const std::string& fields_json) {
  {
    std::lock_guard<std::mutex> g(m_);
    events_.emplace_back(type, cycle, t_s, fields_json);
    pending_ |= EVENTS;
  }
  cv_.notify_all();
}

// --- QueueLink: Python's side -------------------------------------------------------------------

int QueueLink::wait(double timeout_s) {
  std::unique_lock<std::mutex> g(m_);
  cv_.wait_for(g, std::chrono::duration<double>(timeout_s), [&] { return pending_ != 0; });
  int w = pending_;
  pending_ = 0;
  if (!timing_.empty() || !tasks_.empty()) w |= RECORDS;
  return w;
}

void QueueLink::offer_coefficients(int64_t cycle, double t_eval, std::shared_ptr<const Coefficients> c, bool lockstep_run) {
  {
    std::lock_guard<std::mutex> g(m_);
    if (!latest_ || t_eval >= latest_t_) {
      latest_ = c;
      latest_t_ = t_eval;
    }
    if (lockstep_run) by_cycle_[cycle] = std::move(c);
  }
  core_cv_.notify_all();
}

void QueueLink::deliver_plan(bool rejected, const std::string& message, std::vector<Segment> segments) {
  {
    std::lock_guard<std::mutex> g(m_);
    plan_ready_ = true;
    plan_rejected_ = rejected;
    plan_message_ = message;
    plan_segments_ = std::move(segments);
  }
  core_cv_.notify_all();
}

void QueueLink::deliver_live(const LiveJob& job) {
  {
    std::lock_guard<std::mutex> g(m_);
    live_jobs_.push_back(job);
  }
  core_cv_.notify_all();
}

bool QueueLink::take_plan_request(Vec3& p, Mat3& R, VecN& q) {
  std::lock_guard<std::mutex> g(m_);
  if (!plan_requested_) return false;
  plan_requested_ = false;
  p = plan_p_;
  R = plan_R_;
  q = plan_q_;
  return true;
}

bool QueueLink::take_live_request(LiveSnapshot& snap) {
  std::lock_guard<std::mutex> g(m_);
  if (!live_requested_) return false;
  live_requested_ = false;
  snap = live_snap_;
  return true;
}

void QueueLink::take(std::vector<JointState>& js, std::vector<TimingRecord>& timing, std::vector<TaskRecord>& tasks,
                     std::vector<std::tuple<std::string, int64_t, double, std::string>>& events) {
  std::lock_guard<std::mutex> g(m_);
  js.swap(js_);
  timing.swap(timing_);
  tasks.swap(tasks_);
  events.swap(events_);
  js_.clear();
  timing_.clear();
  tasks_.clear();
  events_.clear();
}

void QueueLink::ended() { notify(ENDED); }

void QueueLink::held(double& latest_t, std::vector<int64_t>& cycles) {
  std::lock_guard<std::mutex> g(m_);
  latest_t = latest_t_;
  cycles.clear();
  for (const auto& [c, _] : by_cycle_) cycles.push_back(c);
}

void QueueLink::stop_waiting() {
  {
    std::lock_guard<std::mutex> g(m_);
    stopping_ = true;
  }
  core_cv_.notify_all();
  cv_.notify_all();
}

// --- the loop thread ----------------------------------------------------------------------------

ServoHost::ServoHost(const ServoParams& params, const FdBusConfig& bus)
    : link(params.n), params_(params), bus_(std::make_unique<SocketBus>(bus)) {
  link.lockstep = params.lockstep;
  core_ = std::make_unique<ServoCore>(params_, bus_.get(), &link);
}

ServoHost::~ServoHost() {
  request_stop();
  link.stop_waiting();
  join();
}

void ServoHost::start(const ServoRunOptions& opt) {
  opt_ = opt;
  running_ = true;
  thread_ = std::thread([this] { run(); });
}

void ServoHost::join() {
  if (thread_.joinable()) thread_.join();
}

void ServoHost::run() {
  tid_ = static_cast<long>(syscall(SYS_gettid));
  rusage before{}, after{};
  getrusage(RUSAGE_THREAD, &before);
  try {
    if (opt_.lockstep) {
      lockstep_loop();
    } else {
      realtime_loop();
    }
  } catch (const std::exception& e) {
    error_ = e.what();
  }
  core_->finish();
  getrusage(RUSAGE_THREAD, &after);
  const double cycles = static_cast<double>(std::max<int64_t>(1, core_->k));
  voluntary_switches = static_cast<double>(after.ru_nvcsw - before.ru_nvcsw) / cycles;
  involuntary_switches = static_cast<double>(after.ru_nivcsw - before.ru_nivcsw) / cycles;
  running_ = false;
  link.ended();
}

void ServoHost::lockstep_loop() {
  ServoCore& c = *core_;
  const double T = params_.period_s;
  c.t0 = monotonic_s();
  while (c.mode != Mode::DONE) {
    double now = monotonic_s();
    c.step(now, now);
    if (c.mode == Mode::FAULT && c.k > 0) {
      // the fault reaction (quick stop, disable voltage) until the drives report it
      while (!c.drives_safe() && c.fault_cycles * T < opt_.fault_exit_s) {
        now = monotonic_s();
        c.step(now, now);
      }
      break;
    }
    if (params_.duration_s >= 0 && static_cast<double>(c.k) * T >= params_.duration_s) c.stop_requested = true;
  }
}

void ServoHost::realtime_loop() {
  ServoCore& c = *core_;
  const double T = params_.period_s, lead = c.lead_s;
  const double t0 = monotonic_s() + 0.01;
  c.t0 = t0;
  int64_t k = 0;
  while (c.mode != Mode::DONE) {
    const double t_sched = t0 + static_cast<double>(k) * T;  // the SYNC deadline; the cycle starts lead before it
    double woke;
    if (monotonic_s() < t_sched - lead) {
      sleep_until(t_sched - lead);
      woke = monotonic_s();
    } else {  // the last cycle's feedback wait ended at this cycle's start: that was its wake-up
      woke = std::isnan(c.deadline_woke_s) ? monotonic_s() : c.deadline_woke_s;
    }
    c.deadline_woke_s = std::nan("");
    c.step(t_sched, woke);
    if (c.mode == Mode::FAULT && (c.drives_safe() || c.fault_cycles * T >= opt_.fault_exit_s)) break;
    if (params_.duration_s >= 0 && woke - t0 >= params_.duration_s) c.stop_requested = true;
    int64_t k_next = k + 1;
    const double late = monotonic_s() - (t0 + static_cast<double>(k_next) * T);
    if (late > opt_.late_start_fraction * T) {
      const int64_t skip = static_cast<int64_t>(std::floor(late / T)) +
                           (std::fmod(late, T) > opt_.late_start_fraction * T ? 1 : 0);
      c.counter(ServoCore::C_SKIPPED_CYCLES) += skip;
      k_next += skip;
    }
    k = k_next;
  }
}

}  // namespace opspace::servo
