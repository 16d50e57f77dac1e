// Python bindings of the servo core: its parameters and segments (controller/servo/core_params.py
// fills them), ServoHost (the servo process), InProcessLockstep (a lockstep run in one process),
// and the pure parts for their tests against the Python oracles.
#include <nanobind/eigen/dense.h>
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>
#include <nanobind/stl/function.h>
#include <nanobind/stl/map.h>
#include <nanobind/stl/pair.h>
#include <nanobind/stl/string.h>
#include <nanobind/stl/tuple.h>
#include <nanobind/stl/vector.h>

#include "opspace/coefficient_body.hpp"
#include "opspace/lockstep.hpp"
#include "opspace/servo_host.hpp"

namespace nb = nanobind;
using namespace opspace;
using namespace opspace::servo;

nb::dict truths_dict(std::vector<plant::Truth>& truths, int n);  // bind_plant.cpp
nb::dict loads_dict(std::vector<plant::LoadRecord>& loads);

namespace {

std::shared_ptr<Coefficients> coefficients_of(nb::dict d) {
  auto c = std::make_shared<Coefficients>();
  auto mat = [&](const char* k) { return nb::cast<Eigen::MatrixXd>(d[k]); };
  auto vec = [&](const char* k) { return nb::cast<Eigen::VectorXd>(d[k]); };
  c->q = vec("q");
  c->n = static_cast<int>(c->q.size());
  c->p_WE = vec("p_WE");
  c->R_WE = mat("R_WE");
  c->J6 = mat("J6");
  c->Lambda6 = mat("Lambda6");
  c->P6 = mat("P6");
  c->B6 = mat("B6");
  c->C6 = mat("C6");
  c->Lambda3 = mat("Lambda3");
  c->P3 = mat("P3");
  c->B3 = mat("B3");
  c->C3 = mat("C3");
  c->Bj = mat("Bj");
  c->Cj = mat("Cj");
  c->g = vec("g");
  c->A = mat("A");
  c->A_inv = mat("A_inv");
  c->sigma_min6 = nb::cast<double>(d["sigma_min6"]);
  c->singular_dims6 = nb::cast<int>(d["singular_dims6"]);
  if (d.contains("grad_log_w6") && !d["grad_log_w6"].is_none()) c->grad_log_w6 = vec("grad_log_w6");
  else c->grad_log_w6 = VecN::Zero(c->n);
  c->has_derivatives = !d["dJ"].is_none();
  if (c->has_derivatives) {
    // dJ: n x 6 x n, C order
    auto dJ = nb::cast<nb::ndarray<const double, nb::ndim<3>, nb::c_contig>>(d["dJ"]);
    for (int i = 0; i < c->n; ++i) {
      c->dJ[i].resize(6, c->n);
      for (int r = 0; r < 6; ++r)
        for (int col = 0; col < c->n; ++col) c->dJ[i](r, col) = dJ(i, r, col);
    }
    c->dg = mat("dg");
  }
  return c;
}

template <class R>
nb::dict timing_columns(const std::vector<R>& v) {
  const size_t r = v.size();
  Eigen::VectorXd cycle(r), sched(r), woke(r), period(r), compute(r), cpu(r), fb(r), cmd(r), age(r), missed(r);
  for (size_t i = 0; i < r; ++i) {
    cycle[i] = static_cast<double>(v[i].cycle);
    sched[i] = v[i].scheduled_s;
    woke[i] = v[i].woke_s;
    period[i] = v[i].period_s;
    compute[i] = v[i].compute_s;
    cpu[i] = v[i].cpu_s;
    fb[i] = v[i].feedback_latency_s;
    cmd[i] = v[i].command_latency_s;
    age[i] = v[i].coeff_age_s;
    missed[i] = v[i].missed ? 1.0 : 0.0;
  }
  nb::dict d;
  d["cycle"] = cycle;
  d["scheduled_s"] = sched;
  d["woke_s"] = woke;
  d["period_s"] = period;
  d["compute_s"] = compute;
  d["cpu_s"] = cpu;
  d["feedback_latency_s"] = fb;
  d["command_latency_s"] = cmd;
  d["coeff_age_s"] = age;
  d["deadline_missed"] = missed;
  return d;
}

nb::dict task_columns(const std::vector<TaskRecord>& v, int n) {
  const size_t r = v.size();
  Eigen::VectorXd cycle(r), t(r), seg(r), mode(r), sat(r), age(r), phase(r);
  Eigen::MatrixXd p_des(r, 3), r_des(r, 3), p(r, 3), ori(r, 3), q(r, n), tau(r, n), w(r, 6), f(r, 3);
  for (size_t i = 0; i < r; ++i) {
    const auto& x = v[i];
    cycle[i] = static_cast<double>(x.cycle);
    t[i] = x.t_s;
    seg[i] = x.segment;
    mode[i] = x.mode;
    sat[i] = x.saturated ? 1.0 : 0.0;
    age[i] = x.coeff_age_cycles;
    phase[i] = x.force_phase;
    p_des.row(i) = x.p_des.transpose();
    r_des.row(i) = x.r_des.transpose();
    p.row(i) = x.p.transpose();
    ori.row(i) = x.ori_err.transpose();
    q.row(i) = x.q.transpose();
    tau.row(i) = x.tau.transpose();
    w.row(i) = x.wrench_S.transpose();
    f.row(i) = x.f_des_W.transpose();
  }
  nb::dict d;
  d["cycle"] = cycle;
  d["t_s"] = t;
  d["segment"] = seg;
  d["mode"] = mode;
  d["p_des_m"] = p_des;
  d["r_des"] = r_des;
  d["p_m"] = p;
  d["ori_err_rad"] = ori;
  d["q_rad"] = q;
  d["tau_Nm"] = tau;
  d["saturated"] = sat;
  d["coeff_age_cycles"] = age;
  d["wrench_S"] = w;
  d["f_des_W"] = f;
  d["force_phase"] = phase;
  return d;
}

nb::list joint_states(const std::vector<JointState>& v) {
  nb::list out;
  for (const auto& js : v)
    out.append(nb::make_tuple(js.seq, js.cycle, js.t_s, Eigen::VectorXd(js.q), Eigen::VectorXd(js.qd),
                              Eigen::VectorXd(js.tau), js.payload_seq, js.payload_kg,
                              Eigen::Vector3d(js.payload_com_T)));
  return out;
}

nb::list events_list(const std::vector<std::tuple<std::string, int64_t, double, std::string>>& v) {
  nb::list out;
  for (const auto& [type, cycle, t, fields] : v) out.append(nb::make_tuple(type, cycle, t, fields));
  return out;
}

// the core's results (servo-result.json's, less what Python adds)
nb::dict results(const ServoCore& c) {
  nb::dict out;
  out["ok"] = c.ok;
  nb::list faults;
  for (const auto& [cycle, reason] : c.faults) {
    nb::dict f;
    f["cycle"] = cycle;
    f["reason"] = reason;
    faults.append(f);
  }
  out["faults"] = faults;
  nb::list rejections;
  for (const auto& r : c.rejections) rejections.append(r);
  out["rejections"] = rejections;
  nb::dict counters;
  for (int i = 0; i < ServoCore::N_COUNTERS; ++i) counters[ServoCore::counter_name(i)] = c.counters[i];
  out["counters"] = counters;
  nb::dict master;
  for (const auto& [k, v] : c.master().counters) master[k.c_str()] = v;
  out["master"] = master;
  out["mode"] = mode_name(c.mode);
  out["lead_s"] = c.lead_s;
  out["t0"] = c.t0;
  out["loop_s"] = c.t_end - c.t0;
  out["pending"] = c.sequence().pending();
  nb::list segments;
  for (const auto& s : c.sequence().segments) {
    nb::dict d;
    d["index"] = s.index;
    d["name"] = s.name;
    d["kind"] = kind_name(s.kind);
    d["duration_s"] = s.duration;
    segments.append(d);
  }
  out["segments"] = segments;
  const int64_t m = std::min<int64_t>(c.phase_cycles, ServoCore::kWindow);
  Eigen::MatrixXd phases(m, ServoCore::kPhases + 1);
  for (int64_t i = 0; i < m; ++i)
    for (int j = 0; j <= ServoCore::kPhases; ++j) phases(i, j) = c.phase_window[static_cast<size_t>(i) * (ServoCore::kPhases + 1) + j];
  out["phase_window_s"] = phases;
  nb::list slow;
  for (const auto& s : c.slowest) {
    nb::list ph;
    for (double x : s.phases) ph.append(x);
    slow.append(nb::make_tuple(s.total, s.cycle, ph, s.cpu));
  }
  out["slowest"] = slow;
  Eigen::VectorXd used(static_cast<Eigen::Index>(c.used_latency_s.size()));
  for (size_t i = 0; i < c.used_latency_s.size(); ++i) used[static_cast<Eigen::Index>(i)] = c.used_latency_s[i];
  out["used_latency_s"] = used;
  return out;
}

}  // namespace

void bind_servo(nb::module_& m) {
  nb::class_<Gains>(m, "Gains")
      .def(nb::init<>())
      .def_rw("kp_pos", &Gains::kp_pos).def_rw("kv_pos", &Gains::kv_pos).def_rw("kp_ori", &Gains::kp_ori)
      .def_rw("kv_ori", &Gains::kv_ori).def_rw("kvq", &Gains::kvq).def_rw("kvf", &Gains::kvf)
      .def_rw("kpf", &Gains::kpf).def_rw("kif", &Gains::kif).def_rw("kpm", &Gains::kpm).def_rw("kim", &Gains::kim)
      .def_rw("kam", &Gains::kam).def_rw("kac", &Gains::kac)
      .def_rw("kp_joint", &Gains::kp_joint).def_rw("kv_joint", &Gains::kv_joint)
      .def_rw("ki_pos", &Gains::ki_pos).def_rw("ki_ori", &Gains::ki_ori);

  nb::class_<Reference>(m, "Reference")
      .def(nb::init<>())
      .def_rw("p", &Reference::p).def_rw("v", &Reference::v).def_rw("a", &Reference::a).def_rw("R", &Reference::R)
      .def_rw("w", &Reference::w).def_rw("dw", &Reference::dw);

  nb::class_<ForceSpec>(m, "ForceSpec")
      .def(nb::init<>())
      .def_rw("f_d_W", &ForceSpec::f_d_W).def_rw("approach_speed_m_s", &ForceSpec::approach_speed_m_s)
      .def_rw("ramp_s", &ForceSpec::ramp_s).def_rw("contact_N", &ForceSpec::contact_N)
      .def_rw("approach_limit_m", &ForceSpec::approach_limit_m).def_rw("align", &ForceSpec::align)
      .def_rw("comply", &ForceSpec::comply).def_rw("n", &ForceSpec::n)
      .def_rw("has_free_axis", &ForceSpec::has_free_axis).def_rw("free_axis", &ForceSpec::free_axis)
      .def_rw("m_d_W", &ForceSpec::m_d_W);

  nb::class_<Trapezoid>(m, "Trapezoid")
      .def(nb::init<>())
      .def_rw("distance", &Trapezoid::distance).def_rw("v", &Trapezoid::v).def_rw("t_ramp", &Trapezoid::t_ramp)
      .def_prop_ro("duration", &Trapezoid::duration)
      .def("__call__", [](const Trapezoid& t, double x) {
        double s, ds, dds;
        t(x, s, ds, dds);
        return nb::make_tuple(s, ds, dds);
      });

  nb::class_<NullSpaceTask>(m, "NullSpaceTask")
      .def(nb::init<>())
      .def_rw("active", &NullSpaceTask::active).def_rw("has_posture", &NullSpaceTask::has_posture)
      .def_rw("q_posture", &NullSpaceTask::q_posture).def_rw("kp_posture", &NullSpaceTask::kp_posture)
      .def_rw("q_lo", &NullSpaceTask::q_lo).def_rw("q_hi", &NullSpaceTask::q_hi)
      .def_rw("kp_limits", &NullSpaceTask::kp_limits).def_rw("kp_singularity", &NullSpaceTask::kp_singularity)
      .def_rw("max_accel", &NullSpaceTask::max_accel)
      .def("acceleration", [](const NullSpaceTask& t, const VecN& q, const VecN& grad) {
        return Eigen::VectorXd(t.acceleration(q, grad));
      });

  nb::class_<Segment> seg(m, "Segment");
  nb::enum_<Segment::Kind>(seg, "Kind")
      .value("hold", Segment::HOLD).value("goto", Segment::GOTO).value("line", Segment::LINE)
      .value("circle", Segment::CIRCLE).value("joint_goto", Segment::JOINT_GOTO).value("force", Segment::FORCE)
      .value("identify_payload", Segment::IDENTIFY_PAYLOAD);
  seg.def(nb::init<>())
      .def_rw("kind", &Segment::kind).def_rw("index", &Segment::index).def_rw("name", &Segment::name)
      .def_rw("duration", &Segment::duration).def_rw("settle_s", &Segment::settle_s)
      .def_rw("p0", &Segment::p0).def_rw("p1", &Segment::p1).def_rw("R0", &Segment::R0).def_rw("R1", &Segment::R1)
      .def_rw("q0", &Segment::q0).def_rw("q1", &Segment::q1).def_rw("m", &Segment::m)
      .def_rw("joint_pd", &Segment::joint_pd).def_rw("has_kvq", &Segment::has_kvq).def_rw("kvq", &Segment::kvq)
      .def_rw("has_perturb", &Segment::has_perturb).def_rw("perturb_qd", &Segment::perturb_qd)
      .def_rw("has_profile", &Segment::has_profile).def_rw("profile", &Segment::profile)
      .def_rw("circle_center", &Segment::circle_center).def_rw("circle_u", &Segment::circle_u)
      .def_rw("circle_v", &Segment::circle_v).def_rw("circle_r", &Segment::circle_r)
      .def_rw("plan_t", &Segment::plan_t).def_rw("plan_q", &Segment::plan_q).def_rw("plan_qd", &Segment::plan_qd)
      .def_rw("has_force", &Segment::has_force).def_rw("force", &Segment::force)
      .def_rw("null_space", &Segment::null_space)
      .def_rw("poses", &Segment::poses).def_rw("move_s", &Segment::move_s).def_rw("dwell_s", &Segment::dwell_s)
      .def_rw("measure_s", &Segment::measure_s)
      .def("reference", [](const Segment& s, double t) {
        const Reference r = s.reference(t);
        return nb::make_tuple(Eigen::Vector3d(r.p), Eigen::Vector3d(r.v), Eigen::Vector3d(r.a), Eigen::Matrix3d(r.R),
                              Eigen::Vector3d(r.w), Eigen::Vector3d(r.dw));
      })
      .def("joint_reference", [](const Segment& s, double t) {
        VecN q, qd, qdd;
        s.joint_reference(t, q, qd, qdd);
        return nb::make_tuple(Eigen::VectorXd(q), Eigen::VectorXd(qd), Eigen::VectorXd(qdd));
      });

  nb::class_<DriveInfo>(m, "DriveInfo")
      .def(nb::init<>())
      .def_rw("node", &DriveInfo::node).def_rw("inc_per_rad", &DriveInfo::inc_per_rad)
      .def_rw("Nm_per_permille", &DriveInfo::Nm_per_permille).def_rw("torque_limit_Nm", &DriveInfo::torque_limit_Nm)
      .def_rw("heartbeat_ms", &DriveInfo::heartbeat_ms);

  nb::class_<ServoParams>(m, "ServoParams")
      .def(nb::init<>())
      .def_rw("n", &ServoParams::n).def_rw("period_s", &ServoParams::period_s).def_rw("lockstep", &ServoParams::lockstep)
      .def_rw("params_every", &ServoParams::params_every).def_rw("coefficient_delay", &ServoParams::coefficient_delay)
      .def_rw("has_scenario", &ServoParams::has_scenario).def_rw("duration_s", &ServoParams::duration_s)
      .def_rw("gains", &ServoParams::gains)
      .def_rw("feedback_timeout_fraction", &ServoParams::feedback_timeout_fraction)
      .def_rw("pipelined_lead_fraction", &ServoParams::pipelined_lead_fraction)
      .def_rw("feedback_loss_fault_s", &ServoParams::feedback_loss_fault_s)
      .def_rw("coefficient_max_age_s", &ServoParams::coefficient_max_age_s)
      .def_rw("start_timeout_s", &ServoParams::start_timeout_s)
      .def_rw("lockstep_stall_timeout_s", &ServoParams::lockstep_stall_timeout_s)
      .def_rw("velocity_filter_hz", &ServoParams::velocity_filter_hz)
      .def_rw("observer_model_acceleration", &ServoParams::observer_model_acceleration)
      .def_rw("second_order", &ServoParams::second_order).def_rw("use_drive_velocity", &ServoParams::use_drive_velocity)
      .def_rw("pipelined", &ServoParams::pipelined).def_rw("friction_mode", &ServoParams::friction_mode)
      .def_rw("heartbeat_period_ms", &ServoParams::heartbeat_period_ms)
      .def_rw("drive_heartbeat_timeout_periods", &ServoParams::drive_heartbeat_timeout_periods)
      .def_rw("safe_hold_kp", &ServoParams::safe_hold_kp).def_rw("safe_hold_kv", &ServoParams::safe_hold_kv)
      .def_rw("stop_timeout_s", &ServoParams::stop_timeout_s)
      .def_rw("max_joint_speed_rad_s", &ServoParams::max_joint_speed_rad_s)
      .def_rw("glitch_fault_samples", &ServoParams::glitch_fault_samples)
      .def_rw("ft_range_N", &ServoParams::ft_range_N).def_rw("ft_range_Nm", &ServoParams::ft_range_Nm)
      .def_rw("max_following_error_m", &ServoParams::max_following_error_m)
      .def_rw("gravity_W", &ServoParams::gravity_W).def_rw("max_payload_kg", &ServoParams::max_payload_kg)
      .def_rw("integral_limit_m_s2", &ServoParams::integral_limit_m_s2)
      .def_rw("integral_limit_rad_s2", &ServoParams::integral_limit_rad_s2)
      .def_rw("settle_cycles", &ServoParams::settle_cycles).def_rw("enable_timeout_s", &ServoParams::enable_timeout_s)
      .def_rw("force_integral_limit_N", &ServoParams::force_integral_limit_N)
      .def_rw("moment_integral_limit_Nm", &ServoParams::moment_integral_limit_Nm)
      .def_rw("max_align_speed_rad_s", &ServoParams::max_align_speed_rad_s)
      .def_rw("max_align_angle_deg", &ServoParams::max_align_angle_deg)
      .def_rw("max_comply_speed_m_s", &ServoParams::max_comply_speed_m_s)
      .def_rw("max_comply_m", &ServoParams::max_comply_m).def_rw("contact_loss_s", &ServoParams::contact_loss_s)
      .def_rw("ft_silence_fault_s", &ServoParams::ft_silence_fault_s)
      .def_rw("joint_pd_kp", &ServoParams::joint_pd_kp).def_rw("joint_pd_kd", &ServoParams::joint_pd_kd)
      .def("set_friction", [](ServoParams& p, const VecN& viscous, const VecN& pos, const VecN& neg, double v_eps) {
        p.friction = FrictionModel{viscous, pos, neg, v_eps};
      })
      .def_rw("drives", &ServoParams::drives).def_rw("ft_present", &ServoParams::ft_present)
      .def_rw("ft_every_sync", &ServoParams::ft_every_sync)
      .def_rw("has_sensor_placement", &ServoParams::has_sensor_placement).def_rw("R_TS", &ServoParams::R_TS)
      .def_rw("p_TS", &ServoParams::p_TS).def_rw("fd", &ServoParams::fd)
      .def_rw("host_clock_timestamps", &ServoParams::host_clock_timestamps)
      .def_rw("emcy_names", &ServoParams::emcy_names).def_rw("max_segments", &ServoParams::max_segments);

  nb::class_<ServoRunOptions>(m, "ServoRunOptions")
      .def(nb::init<>())
      .def_rw("lockstep", &ServoRunOptions::lockstep).def_rw("fault_exit_s", &ServoRunOptions::fault_exit_s)
      .def_rw("late_start_fraction", &ServoRunOptions::late_start_fraction);

  nb::class_<ServoHost> host(m, "ServoHost");
  host.def(nb::init<const ServoParams&, const FdBusConfig&>(), nb::arg("params"), nb::arg("bus"))
      .def("start", &ServoHost::start)
      .def("request_stop", &ServoHost::request_stop)
      .def("join", &ServoHost::join, nb::call_guard<nb::gil_scoped_release>())
      .def_prop_ro("running", &ServoHost::running)
      .def_prop_ro("native_id", &ServoHost::native_id)
      .def_prop_ro("error", &ServoHost::error)
      .def_prop_ro("switches_per_cycle", [](const ServoHost& h) {
        return nb::make_tuple(h.voluntary_switches, h.involuntary_switches);
      })
      .def("results", [](ServoHost& h) { return results(h.core()); })
      .def("wait", [](ServoHost& h, double timeout) {
        nb::gil_scoped_release r;
        return h.link.wait(timeout);
      })
      .def("offer_coefficients", [](ServoHost& h, int64_t cycle, double t_eval, int n,
                                    nb::ndarray<const double, nb::ndim<1>, nb::c_contig, nb::device::cpu> body,
                                    const std::vector<std::string>& fields, bool lockstep) {
        auto coeffs = std::make_shared<Coefficients>();
        read_body(body.data(), body.shape(0), n, fields, *coeffs);
        nb::gil_scoped_release r;
        h.link.offer_coefficients(cycle, t_eval, std::move(coeffs), lockstep);
      }, nb::arg("cycle"), nb::arg("t_eval_s"), nb::arg("n"), nb::arg("body"), nb::arg("fields"), nb::arg("lockstep"),
         "a coefficient set as its message's body (bus/messages.py COEFFICIENTS, validated by the caller)")
      .def("take_plan_request", [](ServoHost& h) -> nb::object {
        Vec3 p;
        Mat3 R;
        VecN q;
        if (!h.link.take_plan_request(p, R, q)) return nb::none();
        return nb::make_tuple(Eigen::Vector3d(p), Eigen::Matrix3d(R), Eigen::VectorXd(q));
      })
      .def("deliver_plan", [](ServoHost& h, bool rejected, const std::string& message, std::vector<Segment> segs) {
        h.link.deliver_plan(rejected, message, std::move(segs));
      })
      .def("set_live_waiting", [](ServoHost& h, bool v) { h.link.set_live_waiting(v); })
      .def("take_live_request", [](ServoHost& h) -> nb::object {
        LiveSnapshot s;
        if (!h.link.take_live_request(s)) return nb::none();
        nb::dict d;
        d["mode"] = mode_name(s.mode);
        d["q"] = Eigen::VectorXd(s.q);
        d["n_segments"] = s.n_segments;
        d["index"] = s.index;
        d["pending"] = s.pending;
        d["last"] = s.last;
        d["p0"] = Eigen::Vector3d(s.p0);
        d["R0"] = Eigen::Matrix3d(s.R0);
        return d;
      })
      .def("deliver_live", [](ServoHost& h, const std::string& reply_id_json, bool replace, nb::object segment,
                              const std::string& error) {
        LiveJob job;
        job.reply_id_json = reply_id_json;
        job.replace = replace;
        job.error = error;
        if (!segment.is_none()) {
          job.has_segment = true;
          job.segment = nb::cast<Segment>(segment);
        }
        h.link.deliver_live(job);
      }, nb::arg("reply_id_json"), nb::arg("replace"), nb::arg("segment").none(), nb::arg("error"))
      .def("take", [](ServoHost& h) {
        std::vector<JointState> js;
        std::vector<TimingRecord> timing;
        std::vector<TaskRecord> tasks;
        std::vector<std::tuple<std::string, int64_t, double, std::string>> events;
        {
          nb::gil_scoped_release r;
          h.link.take(js, timing, tasks, events);
        }
        return nb::make_tuple(joint_states(js), timing_columns(timing),
                              task_columns(tasks, tasks.empty() ? 0 : static_cast<int>(tasks[0].q.size())),
                              events_list(events));
      })
      .def("stop_waiting", [](ServoHost& h) { h.link.stop_waiting(); })
      .def("coefficients_held", [](ServoHost& h) {
        double t;
        std::vector<int64_t> cycles;
        h.link.held(t, cycles);
        return nb::make_tuple(t, cycles);
      })
      .def_prop_ro("dropped_records", [](ServoHost& h) { return h.link.dropped_records; });
  host.attr("EVENTS") = static_cast<int>(QueueLink::EVENTS);
  host.attr("JOINT_STATE") = static_cast<int>(QueueLink::JOINT_STATE);
  host.attr("PLAN") = static_cast<int>(QueueLink::PLAN);
  host.attr("LIVE") = static_cast<int>(QueueLink::LIVE);
  host.attr("RECORDS") = static_cast<int>(QueueLink::RECORDS);
  host.attr("ENDED") = static_cast<int>(QueueLink::ENDED);

  nb::class_<InProcessOptions>(m, "InProcessOptions")
      .def(nb::init<>())
      .def_rw("frame", &InProcessOptions::frame).def_rw("policy", &InProcessOptions::policy)
      .def_rw("derivatives", &InProcessOptions::derivatives).def_rw("lookahead_s", &InProcessOptions::lookahead_s)
      .def_rw("heartbeat_consumer_ms", &InProcessOptions::heartbeat_consumer_ms)
      .def_rw("use_drive_velocity", &InProcessOptions::use_drive_velocity)
      .def_rw("ft_bias_on_start", &InProcessOptions::ft_bias_on_start)
      .def_rw("fault_exit_s", &InProcessOptions::fault_exit_s)
      .def_rw("payload_frame", &InProcessOptions::payload_frame);

  nb::class_<InProcessLockstep>(m, "InProcessLockstep")
      .def("__init__", [](InProcessLockstep* self, const plant::PlantParams& pp, const RobotModel& plant_model,
                          const ServoParams& sp, const RobotModel& params_model, const InProcessOptions& opt,
                          nb::callable plan) {
        Planner planner = [plan](const Vec3& p, const Mat3& R, const VecN& q, bool& rejected, std::string& message,
                                 std::vector<Segment>& segments) {
          nb::gil_scoped_acquire g;
          nb::tuple r = nb::cast<nb::tuple>(plan(Eigen::Vector3d(p), Eigen::Matrix3d(R), Eigen::VectorXd(q)));
          rejected = nb::cast<bool>(r[0]);
          message = nb::cast<std::string>(r[1]);
          segments = nb::cast<std::vector<Segment>>(r[2]);
        };
        new (self) InProcessLockstep(pp, plant_model, sp, params_model, opt, planner);
      })
      .def("run", &InProcessLockstep::run, nb::call_guard<nb::gil_scoped_release>())
      .def_prop_ro("plant", [](InProcessLockstep& s) -> plant::Plant& { return s.plant; }, nb::rv_policy::reference_internal)
      .def("results", [](InProcessLockstep& s) { return results(*s.core); })
      .def("truths", [](InProcessLockstep& s) {
        auto copy = s.truths;
        return truths_dict(copy, static_cast<int>(s.plant.q().size()));
      })
      .def("loads", [](InProcessLockstep& s) {
        auto copy = s.loads;
        return loads_dict(copy);
      })
      .def_ro("plant_events", &InProcessLockstep::plant_events)
      .def("servo_events", [](InProcessLockstep& s) { return events_list(s.servo_events); })
      .def("timing_records", [](InProcessLockstep& s) { return timing_columns(s.timing_records); })
      .def("task_records", [](InProcessLockstep& s) {
        return task_columns(s.task_records, s.task_records.empty() ? 0 : static_cast<int>(s.task_records[0].q.size()));
      })
      .def_ro("evaluations", &InProcessLockstep::evaluations)
      .def_ro("evaluation_s", &InProcessLockstep::evaluation_s);

  // the pure parts, for their tests against the Python oracles
  m.def("exp_so3", [](const Vec3& w) { return Eigen::Matrix3d(exp_so3(w)); });
  m.def("log_so3", [](const Mat3& R) { return Eigen::Vector3d(log_so3(R)); });
  m.def("min_jerk", [](double t) {
    double s, ds, dds;
    min_jerk(t, s, ds, dds);
    return nb::make_tuple(s, ds, dds);
  });
  m.def("force_task_matrices", [](const Vec3& n, bool align, bool comply, nb::object free_axis) {
    Vec3 a;
    if (!free_axis.is_none()) a = nb::cast<Eigen::Vector3d>(free_axis);
    const TaskMatrices tm = force_task_matrices(n, align, comply, free_axis.is_none() ? nullptr : &a);
    return nb::make_tuple(Eigen::MatrixXd(tm.omega), Eigen::MatrixXd(tm.omega_tilde));
  }, nb::arg("n"), nb::arg("align"), nb::arg("comply"), nb::arg("free_axis").none() = nb::none());
  m.def("py_repr", &py_repr);
  m.def("motion_command", [](const Vec3& p, const Mat3& R, const Vec3& v, const Vec3& w, const Reference& ref,
                             const Gains& g, int m_, const Vec3& e_ori) {
    const Vec6 f = motion_command(p, R, v, w, ref, g, m_, e_ori);
    return m_ == 6 ? Eigen::VectorXd(f) : Eigen::VectorXd(f.head<3>());
  });
  m.def("motion_torque", [](nb::dict coeffs, int m_, const VecN& qd, const Eigen::VectorXd& xdot,
                            const Eigen::VectorXd& f_m, double kvq) {
    const auto c = coefficients_of(coeffs);
    LawTerms t;
    t.form(*c);
    VecP qq;
    VecN q2;
    qd_products(qd, qq, q2);
    return Eigen::VectorXd(motion_torque(t, *c, m_, qd, xdot, f_m, kvq, qq, q2));
  });
  m.def("unified_torque", [](nb::dict coeffs, const Eigen::MatrixXd& J, const Eigen::MatrixXd& Lam, int m_,
                             const VecN& qd, const Eigen::VectorXd& xdot, const Eigen::VectorXd& f_m, const Gains& g,
                             nb::object omega, nb::object f_a, nb::object posture, nb::object xdot_f) {
    const auto c = coefficients_of(coeffs);
    TaskMatrices tm;
    if (!omega.is_none()) {
      auto om = nb::cast<nb::tuple>(omega);
      tm.omega = nb::cast<Eigen::MatrixXd>(om[0]);
      tm.omega_tilde = nb::cast<Eigen::MatrixXd>(om[1]);
      tm.motion_only = false;
    }
    Vec6 fa, xf;
    VecN pk;
    if (!f_a.is_none()) fa = nb::cast<Eigen::VectorXd>(f_a);
    if (!xdot_f.is_none()) xf = nb::cast<Eigen::VectorXd>(xdot_f);
    if (!posture.is_none()) pk = nb::cast<Eigen::VectorXd>(posture);
    VecP qq;
    VecN q2;
    qd_products(qd, qq, q2);
    const bool six = m_ == 6;
    return Eigen::VectorXd(unified_torque(J, Lam, c->A, six ? c->B6 : c->B3, six ? c->C6 : c->C3, c->g, qd, xdot, f_m, g,
                                          tm, f_a.is_none() ? nullptr : &fa, posture.is_none() ? nullptr : &pk,
                                          c->A_inv, qq, q2, xdot_f.is_none() ? nullptr : &xf));
  }, nb::arg("coeffs"), nb::arg("J"), nb::arg("Lam"), nb::arg("m"), nb::arg("qd"), nb::arg("xdot"), nb::arg("f_m"),
     nb::arg("gains"), nb::arg("omega").none(), nb::arg("f_a").none(), nb::arg("posture").none(),
     nb::arg("xdot_f").none());
  m.def("predict_across", &predict_across, nb::arg("gap_s"), nb::arg("period_s"));
  m.def("payload_wrench_S", [](double m_kg, const Vec3& com_S, const Mat3& R_WS, const Vec3& g_W) {
    return Eigen::VectorXd(payload_wrench_S(m_kg, com_S, R_WS, g_W));
  });
  nb::class_<PayloadEstimator>(m, "PayloadEstimator")
      .def(nb::init<>())
      .def("add", &PayloadEstimator::add, nb::arg("wrench_S"), nb::arg("R_WS"), nb::arg("g_W"))
      .def_prop_ro("samples", &PayloadEstimator::samples)
      .def("solve", [](const PayloadEstimator& e) {
        const PayloadEstimate r = e.solve();
        nb::dict d;
        d["mass_kg"] = r.mass_kg;
        d["com_S"] = Eigen::Vector3d(r.com_S);
        d["offset"] = Eigen::VectorXd(r.offset);
        d["residual_rms"] = r.residual_rms;
        d["condition"] = r.condition;
        d["samples"] = r.samples;
        return d;
      });
  m.def("joint_computed_torque", [](nb::dict coeffs, const VecN& q, const VecN& qd, const VecN& q_d, const VecN& qd_d,
                                    const VecN& qdd_d, const Gains& g) {
    return Eigen::VectorXd(joint_computed_torque(*coefficients_of(coeffs), q, qd, q_d, qd_d, qdd_d, g));
  });
  m.def("joint_pd_gravity", [](const VecN& g, const VecN& q, const VecN& qd, const VecN& q_d, const VecN& qd_d,
                               const VecN& kp, const VecN& kd) {
    return Eigen::VectorXd(joint_pd_gravity(g, q, qd, q_d, qd_d, kp, kd));
  });
  m.def("friction_torque", [](const VecN& viscous, const VecN& coulomb_pos, const VecN& coulomb_neg, double v_eps,
                              const VecN& qd) {
    FrictionModel f{viscous, coulomb_pos, coulomb_neg, v_eps};
    return Eigen::VectorXd(f.torque(qd));
  });

  nb::class_<JointObserver>(m, "JointObserver")
      .def(nb::init<int, double, double>())
      .def_prop_ro("x", [](const JointObserver& o) { return Eigen::VectorXd(o.x); })
      .def_prop_ro("v", [](const JointObserver& o) { return Eigen::VectorXd(o.v); })
      .def_prop_ro("initialised", [](const JointObserver& o) { return o.initialised; })
      .def_prop_ro("since_s", [](const JointObserver& o) { return Eigen::VectorXd(o.since_s); })
      .def("update", [](JointObserver& o, const VecN& q, const std::vector<bool>& valid, nb::object accel, double dt,
                        nb::object late_q, nb::object late_valid) {
        BoolN v(static_cast<int>(valid.size()));
        for (size_t i = 0; i < valid.size(); ++i) v[static_cast<int>(i)] = valid[i];
        VecN a, lq;
        BoolN lv;
        const bool has_a = !accel.is_none(), has_l = !late_q.is_none();
        if (has_a) a = nb::cast<Eigen::VectorXd>(accel);
        if (has_l) {
          lq = nb::cast<Eigen::VectorXd>(late_q);
          const auto b = nb::cast<std::vector<bool>>(late_valid);
          lv.resize(static_cast<int>(b.size()));
          for (size_t i = 0; i < b.size(); ++i) lv[static_cast<int>(i)] = b[i];
        }
        VecN qo, qdo;
        o.update(q, v, has_a ? &a : nullptr, dt, has_l ? &lq : nullptr, has_l ? &lv : nullptr, qo, qdo);
        return nb::make_tuple(Eigen::VectorXd(qo), Eigen::VectorXd(qdo));
      }, nb::arg("q"), nb::arg("valid"), nb::arg("accel").none(), nb::arg("dt"), nb::arg("late_q").none(),
         nb::arg("late_valid").none());

  nb::class_<ForceGains>(m, "ForceGains")
      .def(nb::init<>())
      .def_rw("kpf", &ForceGains::kpf).def_rw("kif", &ForceGains::kif).def_rw("integral_limit_N", &ForceGains::integral_limit_N)
      .def_rw("loss_s", &ForceGains::loss_s).def_rw("kpm", &ForceGains::kpm).def_rw("kim", &ForceGains::kim)
      .def_rw("integral_limit_Nm", &ForceGains::integral_limit_Nm).def_rw("kam", &ForceGains::kam)
      .def_rw("max_align_speed_rad_s", &ForceGains::max_align_speed_rad_s).def_rw("kac", &ForceGains::kac)
      .def_rw("max_comply_speed_m_s", &ForceGains::max_comply_speed_m_s);

  nb::class_<ForceControl>(m, "ForceControl")
      .def(nb::init<const ForceSpec&, const ForceGains&>())
      .def_prop_ro("phase", [](const ForceControl& f) { return static_cast<int>(f.phase); })
      .def_ro("engaged", &ForceControl::engaged).def_ro("contacts_made", &ForceControl::contacts_made)
      .def_ro("contacts_lost", &ForceControl::contacts_lost).def_ro("no_contact", &ForceControl::no_contact)
      .def_ro("f_contact", &ForceControl::f_contact).def_ro("integral", &ForceControl::integral)
      .def("retarget", &ForceControl::retarget)
      .def("ramp_from_measured", &ForceControl::ramp_from_measured)
      .def("tm", [](const ForceControl& f) {
        return nb::make_tuple(Eigen::MatrixXd(f.tm().omega), Eigen::MatrixXd(f.tm().omega_tilde));
      })
      .def("step", [](ForceControl& f, const Vec3& fa, const Vec3& p, double dt, nb::object m_applied) {
        Vec3 mm;
        const bool has_m = !m_applied.is_none();
        if (has_m) mm = nb::cast<Eigen::Vector3d>(m_applied);
        const ForceCommand c = f.step(fa, p, dt, has_m ? &mm : nullptr);
        return nb::make_tuple(Eigen::VectorXd(c.f_a), Eigen::VectorXd(c.xdot_f), Eigen::Vector3d(c.f_ref_W),
                              static_cast<int>(c.phase));
      }, nb::arg("f_applied_W"), nb::arg("p_W"), nb::arg("dt"), nb::arg("m_applied_W").none());
}
