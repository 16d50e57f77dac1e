// Python binding of the servo's cyclic CiA 402 master on its own (CyclicMaster): the emulator's
// bench holds the arm with it, and the tests put frames from the emulator's encoders through it.
// The servo's cycle uses the same Master inside ServoCore; nothing here is a second path.
#include <nanobind/eigen/dense.h>
#include <nanobind/nanobind.h>
#include <nanobind/stl/map.h>
#include <nanobind/stl/optional.h>
#include <nanobind/stl/string.h>
#include <nanobind/stl/vector.h>

#include <optional>
#include <stdexcept>

#include "opspace/servo_host.hpp"

namespace nb = nanobind;
using namespace opspace;
using namespace opspace::servo;

namespace {

struct CyclicMaster {
  SocketBus bus;
  Master master;
  Feedback fb;
  CyclicMaster(const FdBusConfig& cfg, const std::vector<DriveInfo>& drives, bool host_clock_timestamps,
               bool use_drive_velocity, bool ft_every_sync)
      : bus(cfg) {
    if (drives.empty() || drives.size() > static_cast<size_t>(kMaxJoints))
      throw std::invalid_argument("CyclicMaster: 1 to 8 drives, not " + std::to_string(drives.size()));
    master.init(&bus, cfg.fd, drives, host_clock_timestamps, use_drive_velocity, ft_every_sync);
    fb.init(static_cast<int>(drives.size()));
  }
};

Eigen::VectorXd vec(const VecN& v) { return Eigen::VectorXd(v); }
Eigen::Array<int64_t, Eigen::Dynamic, 1> ints(const IntN& v) { return v; }
Eigen::Array<bool, Eigen::Dynamic, 1> bools(const BoolN& v) { return v; }

}  // namespace

void bind_master(nb::module_& m) {
  using GIL = nb::call_guard<nb::gil_scoped_release>;
  nb::class_<CyclicMaster>(m, "CyclicMaster",
                           "The servo's cyclic master (SYNC, RPDOs out; TPDOs, F/T, EMCY, heartbeats in) on a bus's "
                           "file descriptors (bus.core_bus.fd_bus_config), with the feedback of the current cycle.")
      .def(nb::init<const FdBusConfig&, const std::vector<DriveInfo>&, bool, bool, bool>(), nb::arg("bus"),
           nb::arg("drives"), nb::arg("host_clock_timestamps"), nb::arg("use_drive_velocity") = false,
           nb::arg("ft_every_sync") = false)
      .def("send_sync", [](CyclicMaster& c, bool with_commands) { return c.master.send_sync(with_commands); },
           nb::arg("with_commands") = false, GIL(),
           "the SYNC (with the staged RPDOs when asked, queued at one instant); the monotonic time just after")
      .def("stage_commands",
           [](CyclicMaster& c, const Eigen::Array<int64_t, Eigen::Dynamic, 1>& controlwords, const Eigen::VectorXd& torque_permille) {
             if (controlwords.size() != c.fb.n || torque_permille.size() != c.fb.n)
               throw nb::value_error("stage_commands: one controlword and one torque per drive");
             c.master.stage_commands(IntN(controlwords), VecN(torque_permille));
           },
           nb::arg("controlwords"), nb::arg("torque_permille"))
      .def("send_commands", [](CyclicMaster& c) { c.master.send_commands(); }, GIL())
      .def("send_heartbeat", [](CyclicMaster& c) { c.master.send_heartbeat(); }, GIL())
      .def("reset", [](CyclicMaster& c) { c.fb.reset(); }, "a new cycle: the drives' feedback is per cycle")
      .def("collect",
           [](CyclicMaster& c, std::optional<double> deadline_s, double stall_s, double ft_grace_s) {
             nb::gil_scoped_release r;
             return c.master.collect(c.fb, deadline_s.has_value(), deadline_s.value_or(0.0), stall_s, ft_grace_s > 0.0,
                                     ft_grace_s, false, nullptr);
           },
           nb::arg("deadline_s").none(), nb::arg("stall_s") = 10.0, nb::arg("ft_grace_s") = 0.0,
           "frames as they come until every drive's sample is in (true) or the deadline (monotonic; None: the stall "
           "time); then up to ft_grace_s more for the F/T sensor's sample of this SYNC")
      .def("collect_at",
           [](CyclicMaster& c, double deadline_s) {
             nb::gil_scoped_release r;
             double woke;
             return c.master.collect_at(c.fb, deadline_s, woke);
           },
           nb::arg("deadline_s"), "one wake-up at the deadline, every frame that came told by its receive stamp")
      .def("drain", [](CyclicMaster& c) { c.master.drain(c.fb); }, GIL(), "what waits: the last cycle's (late)")
      .def_prop_ro("counters", [](const CyclicMaster& c) {
        std::map<std::string, int64_t> out(c.master.counters.begin(), c.master.counters.end());
        return out;
      })
      .def_prop_ro("cycle", [](const CyclicMaster& c) { return c.master.cycle; })
      .def_prop_ro("host_clock_timestamps", [](const CyclicMaster& c) { return c.master.host_clock_timestamps; })
      // the feedback
      .def_prop_ro("got_position", [](const CyclicMaster& c) { return bools(c.fb.got_position); })
      .def_prop_ro("position_inc", [](const CyclicMaster& c) { return vec(c.fb.position_inc); })
      .def_prop_ro("statusword", [](const CyclicMaster& c) { return ints(c.fb.statusword); })
      .def_prop_ro("got_velocity", [](const CyclicMaster& c) { return bools(c.fb.got_velocity); })
      .def_prop_ro("velocity_inc_s", [](const CyclicMaster& c) { return vec(c.fb.velocity_inc_s); })
      .def_prop_ro("got_late", [](const CyclicMaster& c) { return bools(c.fb.got_late); })
      .def_prop_ro("late_position_inc", [](const CyclicMaster& c) { return vec(c.fb.late_position_inc); })
      .def_prop_ro("late_statusword", [](const CyclicMaster& c) { return ints(c.fb.late_statusword); })
      .def_prop_ro("got_wrench", [](const CyclicMaster& c) { return c.fb.got_wrench; })
      .def_prop_ro("sample_after_sync", [](const CyclicMaster& c) { return c.fb.sample_after_sync; })
      .def_prop_ro("wrench", [](const CyclicMaster& c) -> nb::object {
        if (!c.fb.has_wrench) return nb::none();
        const int* a = c.fb.wrench_a;
        const int* b = c.fb.wrench_b;
        return nb::make_tuple(nb::make_tuple(a[0], a[1], a[2], a[3]), nb::make_tuple(b[0], b[1], b[2], b[3]));
      }, "the sensor's last whole sample: the 0x187 frame's four counts, then the 0x287's")
      .def_prop_ro("emcy", [](const CyclicMaster& c) {
        nb::list out;
        for (const auto& e : c.fb.emcy)
          out.append(nb::make_tuple(e.node, e.code, e.reg, nb::bytes(reinterpret_cast<const char*>(e.manufacturer), 5)));
        return out;
      }, "(node, error code, error register, manufacturer bytes) heard this cycle")
      .def_prop_ro("heartbeats", [](const CyclicMaster& c) {
        nb::list out;
        for (const auto& [node, state] : c.fb.heartbeats) out.append(nb::make_tuple(node, state));
        return out;
      })
      .def_prop_ro("last_frame_s", [](const CyclicMaster& c) { return c.fb.last_frame_s; },
                   "when this cycle's last drive frame came (monotonic)");
}
