// The emulator's process core: the Plant behind a lock, and the thread that runs it on a bus
// (plant_emulator/process.py starts it and serves it from Python: SDO, telemetry).
//
// Real time: physics follows the monotonic clock; the loop sleeps until the next modelled
// frame release or a tick, takes every frame at its arrival (its kernel stamp), advances the arm
// to the last instant the socket was found empty, and releases what has finished on the wire.
// Lockstep: time stands still between SYNCs; SYNC k advances physics to k periods and every
// answer is released at once in wire order, so the frames depend only on the frames received.
// The loop never waits on Python but in lockstep for an SDO request's answer (virtual time
// stands still meanwhile, and the answer must be on the wire before the next frame is taken).
#pragma once

#include <pthread.h>

#include <algorithm>
#include <atomic>
#include <condition_variable>
#include <memory>
#include <mutex>
#include <thread>

#include "opspace/io.hpp"
#include "opspace/plant.hpp"

namespace opspace {

// a mutex with priority inheritance: a FIFO loop waiting for it lifts the holder
class PiMutex {
 public:
  PiMutex();
  ~PiMutex();
  void lock();
  void unlock();
  bool try_lock();
  PiMutex(const PiMutex&) = delete;

 private:
  pthread_mutex_t m_;
};

// the real-time loop's time of a received frame: its receive stamp (the host's wall clock, 0: none)
// on the loop's clock (w2l: loop time - wall time, when the bus stamps on the host's clock),
// never before the physics already is, nor after now
inline double arrival_s(double stamp_wall, double now_s, double physics_s, bool has_w2l, double w2l) {
  if (!has_w2l || stamp_wall == 0.0) return now_s;
  return std::min(std::max(stamp_wall + w2l, physics_s), now_s);
}

struct PlantRunOptions {
  bool lockstep = false;
  double sync_period_s = 0.001;
  double release_resolution_s = 50e-6;  // real time: frames finishing this close to now go together
  bool wall_stamps = true;  // the bus stamps frames on this host's wall clock
  double duration_s = -1.0;  // stop after this much physics time (< 0: until stopped)
  int truth_batch = 1;       // wake the service every so many truths
  int load_batch = 100;
  int note_fd = -1;  // lockstep: a datagram socket connected to the master's, for answer notes (can.hpp)
};

class PlantHost {
 public:
  PlantHost(const plant::PlantParams& params, const RobotModel& arm);
  ~PlantHost();

  plant::Plant plant;  // use only under lock() while the runner runs
  PiMutex mutex;

  void start(const FdBusConfig& bus, const PlantRunOptions& opt);
  void request_stop();
  void join();
  bool running() const { return running_.load(); }
  long native_id() const { return tid_.load(); }
  std::string error() const;  // what ended the loop, if it failed

  // the service's side (a Python thread): wait for something to do (SDO requests, telemetry,
  // the loop's end); then, under lock(), take and answer; sdo_served() lets a lockstep loop go on
  enum Wake { SDO = 1, TELEMETRY = 2, ENDED = 4 };
  int wait(double timeout_s);
  void sdo_served();
  void wake_loop();  // an answer was submitted: the real-time loop looks at the wire again
  // the telemetry gathered since the last call (under the lock)
  void take_telemetry(std::vector<plant::Truth>& truths, std::vector<plant::LoadRecord>& loads,
                      std::vector<std::string>& events);
  int64_t send_errors() const;
  // the loop thread's context switches over its run, per SYNC: wake-ups (voluntary) and preemptions
  double voluntary_switches = 0, involuntary_switches = 0;

 private:
  std::unique_ptr<FdBus> bus_;
  PlantRunOptions opt_;
  std::thread thread_;
  std::atomic<bool> stop_{false}, running_{false};
  std::atomic<long> tid_{0};
  std::mutex wake_m_;
  std::condition_variable wake_cv_;
  int pending_wake_ = 0;
  bool sdo_waiting_ = false;
  std::string error_;
  std::vector<CanFrame> out_;
  size_t events_stamped_ = 0;

  void run();
  void realtime_loop();
  void lockstep_loop();
  void notify(int what);
  int release_and_send(double now);  // how many of out_ went out
  void after_frame();  // lockstep: SDO served before the answers go out
  void check_telemetry();
};

}  // namespace opspace
