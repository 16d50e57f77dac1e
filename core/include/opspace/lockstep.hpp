// A lockstep run in one process: the emulator, the servo and the parameter level's evaluation in
// one thread, the same cores the processes run (Plant, ServoCore, RobotModel::evaluate), the same
// frames through an in-memory bus with the same wire model, the coefficients handed over as the
// parameter level computes them (at q + qd lookahead, for the joint state of every params period).
//
// What the processes do before the cycles is done directly: the drives configured as the
// servo's SDO writes configure them (mode CST, heartbeat consumer, TPDO2), the master's view of
// each drive from the values of its object dictionary; then NMT start and the F/T bias command go
// over the bus as frames. A run is a pure function of its parameters: tests/test_lockstep.py
// checks its report equals the processes' report.
#pragma once

#include <deque>
#include <functional>
#include <memory>
#include <string>
#include <tuple>
#include <vector>

#include "opspace/plant.hpp"
#include "opspace/servo.hpp"

namespace opspace {

struct InProcessOptions {
  int frame = 0;  // the operational point of the parameter level's model
  SingularityPolicy policy;
  bool derivatives = false;
  double lookahead_s = 0.0;
  int heartbeat_consumer_ms = 0;  // written to each drive's 0x1016
  bool use_drive_velocity = false;
  bool ft_bias_on_start = true;
  double fault_exit_s = 2.0;
  int payload_frame = 0;  // where an identified payload goes on the parameter level's model (the tool frame)
};

using Planner = std::function<void(const Vec3& p, const Mat3& R, const VecN& q, bool& rejected, std::string& message,
                                   std::vector<servo::Segment>& segments)>;

class InProcessLockstep : public servo::ServoLink, public servo::FrameBus {
 public:
  InProcessLockstep(const plant::PlantParams& pp, const RobotModel& plant_model, const servo::ServoParams& sp,
                    const RobotModel& params_model, const InProcessOptions& opt, Planner planner);
  void run();

  plant::Plant plant;
  RobotModel params_model;
  std::unique_ptr<servo::ServoCore> core;
  // what the processes publish, gathered
  std::vector<plant::Truth> truths;
  std::vector<plant::LoadRecord> loads;
  std::vector<std::string> plant_events;
  std::vector<std::tuple<std::string, int64_t, double, std::string>> servo_events;
  std::vector<servo::TimingRecord> timing_records;
  std::vector<servo::TaskRecord> task_records;
  int64_t evaluations = 0;
  int64_t payload_seq = 0;  // the identified payload the parameter level's model carries (0: none)
  double evaluation_s = 0.0;

  // ServoLink
  void publish_joint_state(const servo::JointState& js) override;
  bool wait_coefficients(int64_t cycle, double timeout_s, std::shared_ptr<const Coefficients>& out) override;
  bool latest_coefficients(double, double&, std::shared_ptr<const Coefficients>&) override { return false; }
  void request_plan(const Vec3& p, const Mat3& R, const VecN& q) override;
  bool take_plan(bool wait, bool& rejected, std::string& message, std::vector<servo::Segment>& segments) override;
  bool live_waiting() override { return false; }
  void live_poll(const servo::LiveSnapshot&) override {}
  bool take_live(bool, servo::LiveJob&) override { return false; }
  void timing(const servo::TimingRecord& r) override { timing_records.push_back(r); }
  void task(const servo::TaskRecord& r) override { task_records.push_back(r); }
  void event(const std::string& type, int64_t cycle, double t_s, const std::string& fields_json) override {
    servo_events.emplace_back(type, cycle, t_s, fields_json);
  }
  // FrameBus (the servo's end)
  bool recv(CanFrame& out, double timeout_s) override;
  int send(const CanFrame* frames, int n) override;
  double wall_now() override { return clock_ += 1.0; }
  bool instant() const override { return true; }
  bool has_notes() const override { return true; }
  bool take_note(AnswerNote& n) override;
  bool wait_note(double) override { return !notes_.empty(); }

 private:
  servo::ServoParams sp_;
  InProcessOptions opt_;
  std::deque<AnswerNote> notes_;
  Planner planner_;
  std::deque<CanFrame> to_servo_;
  std::vector<CanFrame> out_;
  std::map<int64_t, std::shared_ptr<const Coefficients>> by_cycle_;
  int64_t syncs_ = 0;
  double clock_ = 0.0;
  bool plan_ready_ = false, plan_rejected_ = false;
  std::string plan_message_;
  std::vector<servo::Segment> plan_segments_;
  void to_plant(const CanFrame& f);
  void gather();
};

}  // namespace opspace
