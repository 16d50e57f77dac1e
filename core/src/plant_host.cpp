#include "opspace/plant_host.hpp"

#include <sys/resource.h>
#include <sys/syscall.h>
#include <unistd.h>

#include <algorithm>
#include <stdexcept>

namespace opspace {

namespace {
// lockstep: no frame for this long and the telemetry waiting is handed over (a master stepping
// the emulator SYNC by SYNC, waiting for each one's ground truth, gets it; a servo never pauses
// this long, so its run publishes in whole batches)
constexpr double LOCKSTEP_QUIET_S = 0.002;
}  // namespace

PiMutex::PiMutex() {
  pthread_mutexattr_t a;
  pthread_mutexattr_init(&a);
  pthread_mutexattr_setprotocol(&a, PTHREAD_PRIO_INHERIT);
  pthread_mutex_init(&m_, &a);
  pthread_mutexattr_destroy(&a);
}
PiMutex::~PiMutex() { pthread_mutex_destroy(&m_); }
void PiMutex::lock() { pthread_mutex_lock(&m_); }
void PiMutex::unlock() { pthread_mutex_unlock(&m_); }
bool PiMutex::try_lock() { return pthread_mutex_trylock(&m_) == 0; }

PlantHost::PlantHost(const plant::PlantParams& params, const RobotModel& arm) : plant(params, arm) {}

PlantHost::~PlantHost() {
  request_stop();
  join();
}

void PlantHost::start(const FdBusConfig& bus, const PlantRunOptions& opt) {
  if (thread_.joinable()) throw std::logic_error("the plant loop runs already");
  bus_ = std::make_unique<FdBus>(bus);
  opt_ = opt;
  stop_ = false;
  running_ = true;
  thread_ = std::thread([this] { run(); });
}

void PlantHost::request_stop() {
  stop_ = true;
  if (bus_) bus_->wake();
  {
    std::lock_guard<std::mutex> g(wake_m_);
    sdo_waiting_ = false;
  }
  wake_cv_.notify_all();
}

void PlantHost::join() {
  if (thread_.joinable()) thread_.join();
}

std::string PlantHost::error() const { return error_; }

int64_t PlantHost::send_errors() const { return bus_ ? bus_->send_errors : 0; }

void PlantHost::notify(int what) {
  {
    std::lock_guard<std::mutex> g(wake_m_);
    pending_wake_ |= what;
  }
  wake_cv_.notify_all();
}

int PlantHost::wait(double timeout_s) {
  std::unique_lock<std::mutex> g(wake_m_);
  wake_cv_.wait_for(g, std::chrono::duration<double>(timeout_s), [this] { return pending_wake_ != 0; });
  const int w = pending_wake_ | (running_ ? 0 : ENDED);
  pending_wake_ = 0;
  return w;
}

void PlantHost::sdo_served() {
  {
    std::lock_guard<std::mutex> g(wake_m_);
    sdo_waiting_ = false;
  }
  wake_cv_.notify_all();
}

void PlantHost::wake_loop() {
  if (bus_) bus_->wake();
}

void PlantHost::take_telemetry(std::vector<plant::Truth>& truths, std::vector<plant::LoadRecord>& loads,
                               std::vector<std::string>& events) {
  std::lock_guard<PiMutex> g(mutex);
  truths.swap(plant.truths);
  loads.swap(plant.loads);
  events.swap(plant.events);
  plant.truths.clear();
  plant.loads.clear();
  plant.events.clear();
  events_stamped_ = 0;
}

void PlantHost::run() {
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
  getrusage(RUSAGE_THREAD, &after);
  {
    std::lock_guard<PiMutex> g(mutex);
    const double syncs = static_cast<double>(std::max<int64_t>(1, plant.sync_count()));
    voluntary_switches = static_cast<double>(after.ru_nvcsw - before.ru_nvcsw) / syncs;
    involuntary_switches = static_cast<double>(after.ru_nivcsw - before.ru_nivcsw) / syncs;
  }
  running_ = false;
  notify(ENDED);
}

int PlantHost::release_and_send(double now) {
  plant.release(now, out_);
  if (out_.empty()) return 0;
  const int sent = bus_->send(out_.data(), static_cast<int>(out_.size()));
  plant.count_sent(sent, static_cast<int>(out_.size()) - sent);
  return sent;
}

void PlantHost::check_telemetry() {
  // real time: each event carries the host's monotonic time (the supervisor times a servo's
  // death to the drives' torque off across processes)
  if (!opt_.lockstep && events_stamped_ < plant.events.size()) {
    const std::string stamp = ", \"t_mono_s\": " + plant::json_number(monotonic_s()) + "}";
    for (; events_stamped_ < plant.events.size(); ++events_stamped_) {
      auto& e = plant.events[events_stamped_];
      e.pop_back();
      e += stamp;
    }
  }
  int what = 0;
  if (!plant.events.empty()) what |= TELEMETRY;
  if (static_cast<int>(plant.truths.size()) >= opt_.truth_batch) what |= TELEMETRY;
  if (static_cast<int>(plant.loads.size()) >= opt_.load_batch) what |= TELEMETRY;
  if (what) notify(what);
}

void PlantHost::after_frame() {
  if (plant.sdo_requests.empty()) return;
  if (!opt_.lockstep) {
    notify(SDO);
    return;
  }
  // lockstep: the answer goes on the wire before the next frame is taken (virtual time stands still)
  {
    std::lock_guard<std::mutex> g(wake_m_);
    sdo_waiting_ = true;
    pending_wake_ |= SDO;
  }
  wake_cv_.notify_all();
  mutex.unlock();
  {
    std::unique_lock<std::mutex> g(wake_m_);
    wake_cv_.wait(g, [this] { return !sdo_waiting_ || stop_.load(); });
  }
  mutex.lock();
}

void PlantHost::lockstep_loop() {
  const double T = opt_.sync_period_s;
  int64_t syncs = 0;
  {
    std::lock_guard<PiMutex> g(mutex);
    release_and_send(1e300);  // the boot-up frames
  }
  CanFrame f;
  while (!stop_) {
    if (!bus_->recv(f, LOCKSTEP_QUIET_S)) {
      {  // the master went quiet: what telemetry there is goes out now, not at a full batch
        std::lock_guard<PiMutex> g(mutex);
        if (!plant.truths.empty() || !plant.loads.empty()) notify(TELEMETRY);
      }
      // the wall clock only decides how often we look at the stop flag
      if (!bus_->recv(f, 0.2)) continue;
    }
    std::lock_guard<PiMutex> g(mutex);
    const bool sync = f.id == ids::SYNC && !f.extended && !f.remote && f.len <= 1;
    if (sync) {
      // counted here, from the wire: the node's own count stops for a SYNC it does not take
      ++syncs;
      plant.advance(static_cast<double>(syncs) * T);
      plant.handle(f, static_cast<double>(syncs) * T);
    } else {
      plant.handle(f, plant.t());
    }
    after_frame();
    plant.after_sync();
    const int sent = release_and_send(1e300);
    if (sync && opt_.note_fd >= 0) {  // what this SYNC's answer was, after it went out
      send_answer_note(opt_.note_fd, plant.answer_note(out_, static_cast<size_t>(sent)));
    }
    plant.background(plant.t());
    check_telemetry();
    if (opt_.duration_s >= 0 && plant.t() >= opt_.duration_s) break;
  }
}

void PlantHost::realtime_loop() {
  const double t0 = monotonic_s();
  const double tick = std::min(opt_.sync_period_s, 0.001);
  const double slack = opt_.release_resolution_s;
  CanFrame f;
  // a frame is taken at its arrival (its kernel stamp on the host's wall clock), never before the
  // physics already is, nor after it was read; the physics runs up to then first
  auto take = [&](const CanFrame& msg, double now, bool has_w2l, double w2l) {
    const double t = arrival_s(msg.t_wall, now, plant.t(), has_w2l, w2l);
    plant.advance(t);
    plant.handle(msg, t);
    after_frame();
    return t;
  };
  // take what waits in the socket, then advance to when it was last found empty; the drain ends
  // at the first frame that came after it began (an emulator slower than its SYNCs would
  // otherwise drain for ever and never send the answers waiting on the wire)
  auto catch_up = [&](const CanFrame* first) {
    const double began = monotonic_s() - t0;
    const bool has_w2l = opt_.wall_stamps;
    const double w2l = has_w2l ? began - wall_s() : 0.0;
    if (first) take(*first, began, has_w2l, w2l);
    double now;
    for (;;) {
      now = monotonic_s() - t0;  // the socket is looked at after this reading
      if (!bus_->recv(f, 0.0)) break;
      const double t = take(f, now, has_w2l, w2l);
      if (t > began) {
        now = t;
        break;
      }
    }
    plant.advance(now);
    return now;
  };
  double now;
  {
    std::lock_guard<PiMutex> g(mutex);
    now = catch_up(nullptr);
  }
  while (!stop_) {
    double wake;
    {
      std::lock_guard<PiMutex> g(mutex);
      if (opt_.duration_s >= 0 && now >= opt_.duration_s) break;
      release_and_send(now + slack);
      wake = now + tick;
      double next;
      if (plant.next_release(next)) wake = std::min(wake, next - slack);
      check_telemetry();
    }
    const bool got = bus_->recv(f, std::max(0.0, wake - (monotonic_s() - t0)));
    std::lock_guard<PiMutex> g(mutex);
    now = catch_up(got ? &f : nullptr);  // after a timeout too
    release_and_send(now + slack);
    plant.after_sync();
    now = monotonic_s() - t0;
    release_and_send(now + slack);
    plant.background(now);
  }
}

}  // namespace opspace
