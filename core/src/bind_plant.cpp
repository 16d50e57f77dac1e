// Python bindings of the emulator core: its parameters (plant_emulator/core_params.py fills them
// from the [plant] table), the synchronous Plant (tests, the in-process lockstep) and PlantHost,
// the loop thread on a bus (plant_emulator/process.py).
#include <nanobind/eigen/dense.h>
#include <nanobind/nanobind.h>
#include <nanobind/stl/string.h>
#include <nanobind/stl/tuple.h>
#include <nanobind/stl/vector.h>

#include "opspace/plant_host.hpp"

namespace nb = nanobind;
using namespace opspace;
using namespace opspace::plant;

nb::dict truths_dict(std::vector<Truth>& truths, int n);
nb::dict loads_dict(std::vector<LoadRecord>& loads);

namespace {

CanFrame frame_of(uint32_t id, nb::bytes data, bool fd, bool extended, bool remote, bool error) {
  CanFrame f;
  f.id = id;
  const size_t n = std::min<size_t>(data.size(), 64);
  f.len = static_cast<uint8_t>(n);
  std::memcpy(f.data, data.c_str(), n);
  f.fd = fd;
  f.brs = fd;
  f.extended = extended;
  f.remote = remote;
  f.error = error;
  return f;
}

nb::list frames_list(const std::vector<CanFrame>& frames) {
  nb::list out;
  for (const auto& f : frames) out.append(nb::make_tuple(f.id, nb::bytes(reinterpret_cast<const char*>(f.data), f.len)));
  return out;
}

}  // namespace

// the ground truth and the bus load as columns (their zenoh messages' fields); the records taken
nb::dict truths_dict(std::vector<Truth>& truths, int n) {
  const size_t r = truths.size();
  Eigen::MatrixXd q(r, n), qd(r, n), tau(r, n), f(r, 6), state(r, n), brake(r, n);
  Eigen::VectorXd t(r), sync(r);
  for (size_t i = 0; i < r; ++i) {
    const auto& tr = truths[i];
    t[i] = tr.t_s;
    sync[i] = static_cast<double>(tr.sync_count);
    q.row(i) = tr.q.transpose();
    qd.row(i) = tr.qd.transpose();
    tau.row(i) = tr.tau.transpose();
    f.row(i) = tr.f_ext_W.transpose();
    for (int j = 0; j < n; ++j) {
      state(i, j) = tr.drive_state[j];
      brake(i, j) = tr.brake_engaged[j];
    }
  }
  truths.clear();
  nb::dict d;
  d["t_s"] = t;
  d["sync_count"] = sync;
  d["q_rad"] = q;
  d["qd_rad_s"] = qd;
  d["tau_applied_Nm"] = tau;
  d["f_ext_W"] = f;
  d["drive_state"] = state;
  d["brake_engaged"] = brake;
  return d;
}

nb::dict loads_dict(std::vector<LoadRecord>& loads) {
  const size_t r = loads.size();
  Eigen::VectorXd sync(r), t(r), busy(r), frames(r), done(r);
  for (size_t i = 0; i < r; ++i) {
    sync[i] = static_cast<double>(loads[i].sync_count);
    t[i] = loads[i].load.t_start_s;
    busy[i] = loads[i].load.busy_s;
    frames[i] = static_cast<double>(loads[i].load.frames);
    done[i] = loads[i].load.feedback_done_s;
  }
  loads.clear();
  nb::dict d;
  d["sync_count"] = sync;
  d["t_s"] = t;
  d["busy_s"] = busy;
  d["frames"] = frames;
  d["feedback_done_s"] = done;
  return d;
}

namespace {

nb::list take_events(std::vector<std::string>& events) {
  nb::list out;
  for (const auto& e : events) out.append(e);
  events.clear();
  return out;
}

nb::list take_sdo(std::deque<SdoRequest>& requests) {
  nb::list out;
  for (const auto& r : requests)
    out.append(nb::make_tuple(r.id, nb::bytes(reinterpret_cast<const char*>(r.data), 8), r.t));
  requests.clear();
  return out;
}

const char* nmt_name(int s) {
  switch (s) {
    case nmt::BOOTUP: return "BOOTUP";
    case nmt::STOPPED: return "STOPPED";
    case nmt::OPERATIONAL: return "OPERATIONAL";
    case nmt::PRE_OPERATIONAL: return "PRE_OPERATIONAL";
    default: return "UNKNOWN";
  }
}

// plant-status.json, as the Python emulator's status() wrote it (tests/oracles/plant/node.py)
nb::dict status(const Plant& p) {
  nb::dict counters;
  for (const auto& [k, v] : p.counters()) counters[k.c_str()] = v;
  nb::dict drives;
  for (const auto& d : p.drives()) {
    nb::dict e;
    e["state"] = cia402::name(d.state);
    e["nmt"] = nmt_name(d.nmt);
    e["error_code"] = d.error_code;
    e["ignored_controlwords"] = d.ignored_controlwords;
    e["saturated_commands"] = d.saturated_commands;
    e["rpdo_while_not_operational"] = d.rpdo_while_not_operational;
    e["faults"] = d.faults;
    drives[std::to_string(d.p.node).c_str()] = e;
  }
  nb::dict ft;
  ft["nmt"] = nmt_name(p.ft_nmt());
  ft["sample"] = p.ft().sample;
  ft["biased"] = p.ft().biased;
  nb::dict out;
  out["t_s"] = p.t();
  out["sync_count"] = p.sync_count();
  out["counters"] = counters;
  out["drives"] = drives;
  out["faults_injected"] = p.faults_injected();
  out["emcy_sent"] = p.emcy_sent();
  out["ft"] = ft;
  return out;
}

}  // namespace

void bind_plant(nb::module_& m) {
  nb::class_<DriveParams>(m, "DriveParams")
      .def(nb::init<>())
      .def_rw("node", &DriveParams::node).def_rw("gear_ratio", &DriveParams::gear_ratio)
      .def_rw("encoder_cpr", &DriveParams::encoder_cpr).def_rw("rated_torque_mNm", &DriveParams::rated_torque_mNm)
      .def_rw("max_torque_permille", &DriveParams::max_torque_permille)
      .def_rw("rpdo_watchdog_periods", &DriveParams::rpdo_watchdog_periods)
      .def_rw("sync_timeout_s", &DriveParams::sync_timeout_s).def_rw("quick_stop_option", &DriveParams::quick_stop_option)
      .def_rw("quick_stop_damping_Nms", &DriveParams::quick_stop_damping_Nms)
      .def_rw("over_torque_fault", &DriveParams::over_torque_fault)
      .def_rw("has_position_limit", &DriveParams::has_position_limit)
      .def_rw("limit_lo", &DriveParams::limit_lo).def_rw("limit_hi", &DriveParams::limit_hi)
      .def_rw("has_brake", &DriveParams::has_brake)
      .def_prop_ro("increments_per_rad", &DriveParams::increments_per_rad);

  nb::enum_<FrameKind>(m, "FrameKind")
      .value("any", K_ANY).value("TPDO1", K_TPDO1).value("TPDO2", K_TPDO2).value("EMCY", K_EMCY)
      .value("HEARTBEAT", K_HEARTBEAT).value("SDO_TX", K_SDO_TX).value("FT", K_FT).value("OTHER", K_OTHER)
      .value("NMT", K_NMT).value("SYNC", K_SYNC).value("RPDO1", K_RPDO1).value("FT_CMD", K_FT_CMD)
      .value("SDO_RX", K_SDO_RX).value("MASTER_HEARTBEAT", K_MASTER_HEARTBEAT).value("none", K_NONE);

  nb::class_<FaultSpec> fs(m, "FaultSpec");
  nb::enum_<FaultSpec::Kind>(fs, "Kind")
      .value("drop", FaultSpec::DROP).value("delay", FaultSpec::DELAY).value("corrupt", FaultSpec::CORRUPT)
      .value("drive_fault", FaultSpec::DRIVE_FAULT).value("encoder_glitch", FaultSpec::ENCODER_GLITCH)
      .value("bus_off", FaultSpec::BUS_OFF);
  fs.def(nb::init<>())
      .def_rw("kind", &FaultSpec::kind).def_rw("at_s", &FaultSpec::at_s).def_rw("duration_s", &FaultSpec::duration_s)
      .def_rw("frame", &FaultSpec::frame).def_rw("node", &FaultSpec::node).def_rw("probability", &FaultSpec::probability)
      .def_rw("latency_s", &FaultSpec::latency_s).def_rw("code", &FaultSpec::code)
      .def_rw("offset_inc", &FaultSpec::offset_inc);

  nb::class_<Plane>(m, "Plane")
      .def(nb::init<>())
      .def_rw("offset", &Plane::offset).def_rw("n", &Plane::n).def_rw("k", &Plane::k).def_rw("c", &Plane::c)
      .def_rw("mu", &Plane::mu).def_rw("hole", &Plane::hole).def_rw("center", &Plane::center)
      .def_rw("hole_radius", &Plane::hole_radius).def_rw("chamfer", &Plane::chamfer).def_rw("depth", &Plane::depth);

  nb::class_<BusTiming>(m, "BusTiming")
      .def(nb::init<>())
      .def("__init__", [](BusTiming* t, double bitrate, bool fd, double data_bitrate) {
        new (t) BusTiming{bitrate, fd, data_bitrate};
      }, nb::arg("bitrate"), nb::arg("fd"), nb::arg("data_bitrate"))
      .def_rw("bitrate", &BusTiming::bitrate).def_rw("fd", &BusTiming::fd).def_rw("data_bitrate", &BusTiming::data_bitrate)
      .def("duration_s", [](const BusTiming& t, uint32_t id, nb::bytes data) {
        return t.duration_s(id, reinterpret_cast<const uint8_t*>(data.c_str()), static_cast<int>(data.size()));
      });

  nb::class_<PlantParams>(m, "PlantParams")
      .def(nb::init<>())
      .def_rw("n", &PlantParams::n).def_rw("dt", &PlantParams::dt).def_rw("sync_period_s", &PlantParams::sync_period_s)
      .def_rw("lockstep", &PlantParams::lockstep).def_rw("alpha", &PlantParams::alpha)
      .def_rw("viscous", &PlantParams::viscous).def_rw("tc_pos", &PlantParams::tc_pos).def_rw("tc_neg", &PlantParams::tc_neg)
      .def_rw("v_eps", &PlantParams::v_eps).def_rw("q_min", &PlantParams::q_min).def_rw("q_max", &PlantParams::q_max)
      .def_rw("k_stop", &PlantParams::k_stop).def_rw("c_stop", &PlantParams::c_stop)
      .def_prop_rw("has_brake",
                   [](const PlantParams& p) {
                     std::vector<bool> v;
                     for (int i = 0; i < p.has_brake.size(); ++i) v.push_back(p.has_brake[i]);
                     return v;
                   },
                   [](PlantParams& p, const std::vector<bool>& v) {
                     p.has_brake.resize(static_cast<int>(v.size()));
                     for (size_t i = 0; i < v.size(); ++i) p.has_brake[static_cast<int>(i)] = v[i];
                   })
      .def_rw("hold", &PlantParams::hold).def_rw("k_brake", &PlantParams::k_brake).def_rw("c_brake", &PlantParams::c_brake)
      .def_rw("q0", &PlantParams::q0).def_rw("drives", &PlantParams::drives)
      .def_rw("heartbeat_producer_ms", &PlantParams::heartbeat_producer_ms)
      .def_rw("ft_enabled", &PlantParams::ft_enabled).def_rw("ft_every_sync", &PlantParams::ft_every_sync)
      .def_rw("ft_noise_N", &PlantParams::ft_noise_N).def_rw("ft_noise_Nm", &PlantParams::ft_noise_Nm)
      .def_rw("ft_offset", &PlantParams::ft_offset).def_rw("ft_cutoff_hz", &PlantParams::ft_cutoff_hz)
      .def("set_ft_rng", [](PlantParams& p, uint64_t sh, uint64_t sl, uint64_t ih, uint64_t il) {
        p.ft_rng[0] = sh;
        p.ft_rng[1] = sl;
        p.ft_rng[2] = ih;
        p.ft_rng[3] = il;
      })
      .def_rw("payload_kg", &PlantParams::payload_kg).def_rw("payload_com_m", &PlantParams::payload_com_m)
      .def_rw("planes", &PlantParams::planes).def_rw("face_radius_m", &PlantParams::face_radius_m)
      .def_rw("faults", &PlantParams::faults).def_rw("fault_seed", &PlantParams::fault_seed)
      .def_rw("truth_every_n_syncs", &PlantParams::truth_every_n_syncs).def_rw("timing", &PlantParams::timing);

  nb::class_<Plant>(m, "Plant")
      .def(nb::init<const PlantParams&, const RobotModel&>(), nb::arg("params"), nb::arg("arm"))
      .def("boot", &Plant::boot)
      .def("handle", [](Plant& p, uint32_t id, nb::bytes data, double t, bool fd, bool extended, bool remote, bool error) {
        p.handle(frame_of(id, data, fd, extended, remote, error), t);
      }, nb::arg("can_id"), nb::arg("data"), nb::arg("t"), nb::arg("fd") = false, nb::arg("extended") = false,
         nb::arg("remote") = false, nb::arg("error") = false)
      .def("advance", &Plant::advance)
      .def("after_sync", &Plant::after_sync)
      .def("release", [](Plant& p, double now) {
        std::vector<CanFrame> out;
        p.release(now, out);
        p.count_sent(static_cast<int>(out.size()), 0);
        return frames_list(out);
      })
      .def("next_release", [](Plant& p) -> nb::object {
        double t;
        if (p.next_release(t)) return nb::float_(t);
        return nb::none();
      })
      .def("background", &Plant::background)
      .def("take_truths", [](Plant& p) { return truths_dict(p.truths, static_cast<int>(p.q().size())); })
      .def("take_loads", [](Plant& p) { return loads_dict(p.loads); })
      .def("take_events", [](Plant& p) { return take_events(p.events); })
      .def("take_sdo", [](Plant& p) { return take_sdo(p.sdo_requests); })
      .def("submit", [](Plant& p, double t, uint32_t id, nb::bytes data) {
        p.submit(t, id, reinterpret_cast<const uint8_t*>(data.c_str()), static_cast<int>(data.size()));
      })
      .def("after_sdo", &Plant::after_sdo)
      .def("drive_get", [](const Plant& p, int j, const std::string& f) {
        double v;
        if (!p.drive_get(j, f, v)) throw nb::key_error(f.c_str());
        return v;
      })
      .def("drive_set", &Plant::drive_set)
      .def("ft_command", &Plant::ft_command)
      .def_prop_rw("ft_every_sync", [](const Plant& p) { return p.ft_every_sync(); },
                   [](Plant& p, bool v) { p.set_ft_every_sync(v); })
      .def_prop_rw("ft_heartbeat_ms", [](const Plant& p) { return p.ft_heartbeat_ms(); },
                   [](Plant& p, int v) { p.set_ft_heartbeat_ms(v); })
      .def("ft_live", [](const Plant& p) {
        const auto& ft = p.ft();
        return nb::make_tuple(nb::make_tuple(ft.counts[0], ft.counts[1], ft.counts[2], ft.counts[3], ft.counts[4],
                                             ft.counts[5]), ft.status, ft.sample);
      })
      .def_prop_ro("t", &Plant::t)
      .def_prop_ro("sync_count", &Plant::sync_count)
      .def_prop_ro("q", [](const Plant& p) { return Eigen::VectorXd(p.q()); })
      .def_prop_ro("qd", [](const Plant& p) { return Eigen::VectorXd(p.qd()); })
      .def_prop_ro("tau_motor", [](const Plant& p) { return Eigen::VectorXd(p.tau_motor()); })
      .def_prop_ro("f_ext_W", [](const Plant& p) { return Eigen::VectorXd(p.f_ext_W()); })
      .def_prop_ro("wrench_S", [](const Plant& p) { return Eigen::VectorXd(p.wrench_S()); })
      .def_prop_ro("node_ids", &Plant::node_ids)
      .def("drive_states", [](const Plant& p) {
        std::vector<int> out;
        for (const auto& d : p.drives()) out.push_back(d.state);
        return out;
      })
      .def("brakes_engaged", [](const Plant& p) {
        std::vector<bool> out;
        for (const auto& d : p.drives()) out.push_back(d.brake_engaged());
        return out;
      })
      .def("truth", [](const Plant& p) {
        std::vector<Truth> one{p.truth()};
        return truths_dict(one, static_cast<int>(p.q().size()));
      })
      .def("energy_J", &Plant::energy_J)
      .def("status", [](const Plant& p) { return status(p); });

  nb::class_<FdBusConfig>(m, "FdBusConfig")
      .def(nb::init<>())
      .def_rw("kind", &FdBusConfig::kind).def_rw("rx_fd", &FdBusConfig::rx_fd).def_rw("tx_fd", &FdBusConfig::tx_fd)
      .def_rw("dest_group", &FdBusConfig::dest_group).def_rw("dest_port", &FdBusConfig::dest_port)
      .def_rw("own_port", &FdBusConfig::own_port).def_rw("drop_own", &FdBusConfig::drop_own)
      .def_rw("fd", &FdBusConfig::fd).def_rw("note_fd", &FdBusConfig::note_fd)
      .def_prop_rw("accept", [](const FdBusConfig& c) { return nb::bytes(reinterpret_cast<const char*>(c.accept.data()), c.accept.size()); },
                   [](FdBusConfig& c, nb::bytes b) { c.accept.assign(b.c_str(), b.c_str() + b.size()); });

  nb::class_<PlantRunOptions>(m, "PlantRunOptions")
      .def(nb::init<>())
      .def_rw("lockstep", &PlantRunOptions::lockstep).def_rw("sync_period_s", &PlantRunOptions::sync_period_s)
      .def_rw("release_resolution_s", &PlantRunOptions::release_resolution_s)
      .def_rw("wall_stamps", &PlantRunOptions::wall_stamps).def_rw("duration_s", &PlantRunOptions::duration_s)
      .def_rw("truth_batch", &PlantRunOptions::truth_batch).def_rw("load_batch", &PlantRunOptions::load_batch)
      .def_rw("note_fd", &PlantRunOptions::note_fd);

  nb::class_<PlantHost> host(m, "PlantHost");
  host.def(nb::init<const PlantParams&, const RobotModel&>(), nb::arg("params"), nb::arg("arm"))
      .def_prop_ro("plant", [](PlantHost& h) -> Plant& { return h.plant; }, nb::rv_policy::reference_internal)
      .def("acquire", [](PlantHost& h) {
        nb::gil_scoped_release r;
        h.mutex.lock();
      })
      .def("release_lock", [](PlantHost& h) { h.mutex.unlock(); })
      .def("start", &PlantHost::start)
      .def("request_stop", &PlantHost::request_stop)
      .def("join", &PlantHost::join, nb::call_guard<nb::gil_scoped_release>())
      .def_prop_ro("running", &PlantHost::running)
      .def_prop_ro("native_id", &PlantHost::native_id)
      .def_prop_ro("error", &PlantHost::error)
      .def_prop_ro("send_errors", &PlantHost::send_errors)
      .def("wait", &PlantHost::wait, nb::call_guard<nb::gil_scoped_release>())
      .def("sdo_served", &PlantHost::sdo_served)
      .def("take_telemetry", [](PlantHost& h) {
        std::vector<Truth> truths;
        std::vector<LoadRecord> loads;
        std::vector<std::string> events;
        {
          nb::gil_scoped_release r;
          h.take_telemetry(truths, loads, events);
        }
        const int n = static_cast<int>(h.plant.q().size());
        return nb::make_tuple(truths_dict(truths, n), loads_dict(loads), take_events(events));
      })
      .def_prop_ro("switches_per_sync", [](const PlantHost& h) {
        return nb::make_tuple(h.voluntary_switches, h.involuntary_switches);
      })
      .def("wake_loop", &PlantHost::wake_loop);
  host.attr("SDO") = static_cast<int>(PlantHost::SDO);
  host.attr("TELEMETRY") = static_cast<int>(PlantHost::TELEMETRY);
  host.attr("ENDED") = static_cast<int>(PlantHost::ENDED);

  m.def("json_number", &json_number);
  m.def("arrival_s", &arrival_s, nb::arg("stamp_wall"), nb::arg("now_s"), nb::arg("physics_s"), nb::arg("has_w2l"),
        nb::arg("w2l"));
  m.def("frame_bits", [](uint32_t id, nb::bytes data, bool fd, bool brs, bool extended) {
    const auto* d = reinterpret_cast<const uint8_t*>(data.c_str());
    const int n = static_cast<int>(data.size());
    const FrameBits b = fd ? fd_frame_bits(id, d, n, extended, brs) : classic_frame_bits(id, d, n, extended);
    return nb::make_tuple(b.nominal_bits, b.data_bits, b.stuff_bits);
  }, nb::arg("can_id"), nb::arg("data"), nb::arg("fd") = false, nb::arg("brs") = true, nb::arg("extended") = false);
}
