#include "opspace/lockstep.hpp"

#include "opspace/io.hpp"

namespace opspace {

InProcessLockstep::InProcessLockstep(const plant::PlantParams& pp, const RobotModel& plant_model,
                                     const servo::ServoParams& sp, const RobotModel& pm, const InProcessOptions& opt,
                                     Planner planner)
    : plant(pp, plant_model), params_model(pm), sp_(sp), opt_(opt), planner_(std::move(planner)) {
  core = std::make_unique<servo::ServoCore>(sp_, this, this);
}

void InProcessLockstep::to_plant(const CanFrame& f) {
  // as the emulator's lockstep loop takes a frame: SYNC k at k periods, the rest at its time;
  // every answer released at once, in wire order
  const bool sync = f.id == ids::SYNC && !f.extended && !f.remote && f.len <= 1;
  if (sync) {
    ++syncs_;
    const double t = static_cast<double>(syncs_) * sp_.period_s;
    plant.advance(t);
    plant.handle(f, t);
  } else {
    plant.handle(f, plant.t());
  }
  plant.sdo_requests.clear();  // no SDO in a run in one process (the drives are configured directly)
  plant.after_sync();
  plant.release(1e300, out_);
  plant.count_sent(static_cast<int>(out_.size()), 0);
  if (sync) notes_.push_back(plant.answer_note(out_, out_.size()));
  for (auto& o : out_) {
    o.t_wall = clock_ += 1.0;
    to_servo_.push_back(o);
  }
  plant.background(plant.t());
  gather();
}

void InProcessLockstep::gather() {
  for (auto& t : plant.truths) truths.push_back(t);
  plant.truths.clear();
  for (auto& l : plant.loads) loads.push_back(l);
  plant.loads.clear();
  for (auto& e : plant.events) plant_events.push_back(e);
  plant.events.clear();
}

bool InProcessLockstep::recv(CanFrame& out, double) {
  if (to_servo_.empty()) return false;
  out = to_servo_.front();
  to_servo_.pop_front();
  return true;
}

bool InProcessLockstep::take_note(AnswerNote& n) {
  if (notes_.empty()) return false;
  n = notes_.front();
  notes_.pop_front();
  return true;
}

int InProcessLockstep::send(const CanFrame* frames, int n) {
  for (int i = 0; i < n; ++i) to_plant(frames[i]);
  return n;
}

void InProcessLockstep::publish_joint_state(const servo::JointState& js) {
  // the parameter level's lockstep: one evaluation per joint state, at q + qd lookahead, with the
  // payload the servo identified last (as controller/params/loop.py takes it)
  if (js.payload_seq != payload_seq) {
    params_model.set_payload(opt_.payload_frame, js.payload_kg, js.payload_com_T);
    payload_seq = js.payload_seq;
  }
  VecN q = js.q;
  if (opt_.lookahead_s) q = js.q + js.qd * opt_.lookahead_s;
  auto c = std::make_shared<Coefficients>();
  const double t = monotonic_s();
  params_model.evaluate(q, opt_.frame, opt_.policy, opt_.derivatives, *c);
  evaluation_s += monotonic_s() - t;
  ++evaluations;
  by_cycle_[js.cycle] = std::move(c);
}

bool InProcessLockstep::wait_coefficients(int64_t cycle, double, std::shared_ptr<const Coefficients>& out) {
  auto it = by_cycle_.find(cycle);
  const bool found = it != by_cycle_.end();
  if (found) out = it->second;
  by_cycle_.erase(by_cycle_.begin(), by_cycle_.lower_bound(cycle));
  return found;
}

void InProcessLockstep::request_plan(const Vec3& p, const Mat3& R, const VecN& q) {
  plan_segments_.clear();
  planner_(p, R, q, plan_rejected_, plan_message_, plan_segments_);
  plan_ready_ = true;
}

bool InProcessLockstep::take_plan(bool, bool& rejected, std::string& message, std::vector<servo::Segment>& segments) {
  if (!plan_ready_) return false;
  plan_ready_ = false;
  rejected = plan_rejected_;
  message = plan_message_;
  segments = std::move(plan_segments_);
  return true;
}

void InProcessLockstep::run() {
  // what the servo's configuration did by SDO, then NMT start and the bias command as frames
  plant.boot();
  plant.release(1e300, out_);  // the boot-up frames, which the master's configuration consumed
  plant.count_sent(static_cast<int>(out_.size()), 0);
  for (int j = 0; j < sp_.n; ++j) {
    plant.drive_set(j, "mode", 10);
    plant.drive_set(j, "heartbeat_consumer_ms", opt_.heartbeat_consumer_ms);
    plant.drive_set(j, "tpdo2_enabled", opt_.use_drive_velocity ? 1 : 0);
    plant.after_sdo(true);
  }
  const uint8_t start[2] = {nmt::START, 0};
  CanFrame f = make_frame(ids::NMT, start, 2, sp_.fd);
  to_plant(f);
  if (opt_.ft_bias_on_start && sp_.ft_present) {
    const uint8_t bias = ft::CMD_BIAS;
    f = make_frame(ids::RPDO1 + ids::ft_node(sp_.n), &bias, 1, sp_.fd);
    to_plant(f);
  }
  to_servo_.clear();
  servo::ServoCore& c = *core;
  const double T = sp_.period_s;
  c.t0 = monotonic_s();
  while (c.mode != servo::Mode::DONE) {
    double now = monotonic_s();
    c.step(now, now);
    if (c.mode == servo::Mode::FAULT && c.k > 0) {
      while (!c.drives_safe() && c.fault_cycles * T < opt_.fault_exit_s) {
        now = monotonic_s();
        c.step(now, now);
      }
      break;
    }
    if (sp_.duration_s >= 0 && static_cast<double>(c.k) * T >= sp_.duration_s) c.stop_requested = true;
  }
  c.finish();
  gather();
}

}  // namespace opspace
