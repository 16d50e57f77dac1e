// Python bindings of the robot model and the coefficient set (robots/core_model.py builds the
// spec from the Python model; controller/params/quantities.py wraps evaluate() and evaluate_into()).
#include <nanobind/eigen/dense.h>
#include <nanobind/nanobind.h>
#include <nanobind/ndarray.h>
#include <nanobind/stl/string.h>
#include <nanobind/stl/vector.h>

#include "opspace/coefficient_body.hpp"
#include "opspace/model.hpp"

namespace nb = nanobind;
using namespace opspace;

namespace {

nb::object array3(const Mat6N* dJ, int n) {
  auto* data = new double[static_cast<size_t>(n) * 6 * n];
  for (int i = 0; i < n; ++i)
    for (int r = 0; r < 6; ++r)
      for (int c = 0; c < n; ++c) data[(i * 6 + r) * n + c] = dJ[i](r, c);
  nb::capsule owner(data, [](void* p) noexcept { delete[] static_cast<double*>(p); });
  return nb::cast(nb::ndarray<nb::numpy, double>(data, {static_cast<size_t>(n), 6, static_cast<size_t>(n)}, owner));
}

}  // namespace

nb::dict coefficients_dict(const Coefficients& c) {
  nb::dict d;
  const int n = c.n;
  d["q"] = Eigen::VectorXd(c.q);
  d["p_WE"] = Eigen::Vector3d(c.p_WE);
  d["R_WE"] = Eigen::Matrix3d(c.R_WE);
  d["J6"] = Eigen::MatrixXd(c.J6);
  d["Lambda6"] = Eigen::MatrixXd(c.Lambda6);
  d["P6"] = Eigen::MatrixXd(c.P6);
  d["B6"] = Eigen::MatrixXd(c.B6);
  d["C6"] = Eigen::MatrixXd(c.C6);
  d["Lambda3"] = Eigen::MatrixXd(c.Lambda3);
  d["P3"] = Eigen::MatrixXd(c.P3);
  d["B3"] = Eigen::MatrixXd(c.B3);
  d["C3"] = Eigen::MatrixXd(c.C3);
  d["Bj"] = Eigen::MatrixXd(c.Bj);
  d["Cj"] = Eigen::MatrixXd(c.Cj);
  d["g"] = Eigen::VectorXd(c.g);
  d["A"] = Eigen::MatrixXd(c.A);
  d["A_inv"] = Eigen::MatrixXd(c.A_inv);
  d["sigma_min6"] = c.sigma_min6;
  d["singular_dims6"] = c.singular_dims6;
  d["grad_log_w6"] = Eigen::VectorXd(c.grad_log_w6);
  if (c.has_derivatives) {
    d["dJ"] = array3(c.dJ, n);
    d["dg"] = Eigen::MatrixXd(c.dg);
  } else {
    d["dJ"] = nb::none();
    d["dg"] = nb::none();
  }
  return d;
}

void bind_model(nb::module_& m) {
  nb::class_<JointSpec> joint(m, "JointSpec");
  nb::enum_<JointSpec::Type>(joint, "Type")
      .value("RX", JointSpec::RX).value("RY", JointSpec::RY).value("RZ", JointSpec::RZ)
      .value("REVOLUTE_UNALIGNED", JointSpec::REVOLUTE_UNALIGNED)
      .value("PX", JointSpec::PX).value("PY", JointSpec::PY).value("PZ", JointSpec::PZ);
  joint.def(nb::init<>())
      .def_rw("type", &JointSpec::type).def_rw("axis", &JointSpec::axis).def_rw("parent", &JointSpec::parent)
      .def_rw("R", &JointSpec::R).def_rw("p", &JointSpec::p).def_rw("mass", &JointSpec::mass)
      .def_rw("lever", &JointSpec::lever).def_rw("inertia", &JointSpec::inertia).def_rw("name", &JointSpec::name);
  nb::class_<FrameSpec>(m, "FrameSpec")
      .def(nb::init<>())
      .def_rw("name", &FrameSpec::name).def_rw("parent_joint", &FrameSpec::parent_joint)
      .def_rw("R", &FrameSpec::R).def_rw("p", &FrameSpec::p);
  nb::class_<ModelSpec>(m, "ModelSpec")
      .def(nb::init<>())
      .def_rw("name", &ModelSpec::name).def_rw("joints", &ModelSpec::joints).def_rw("frames", &ModelSpec::frames)
      .def_rw("armature", &ModelSpec::armature).def_rw("gravity", &ModelSpec::gravity);
  nb::class_<SingularityPolicy>(m, "SingularityPolicy")
      .def(nb::init<>())
      .def("__init__", [](SingularityPolicy* p, double s_hi, double s_lo, bool enabled) {
        new (p) SingularityPolicy{s_hi, s_lo, enabled};
      }, nb::arg("s_hi"), nb::arg("s_lo"), nb::arg("enabled"))
      .def_rw("s_hi", &SingularityPolicy::s_hi).def_rw("s_lo", &SingularityPolicy::s_lo)
      .def_rw("enabled", &SingularityPolicy::enabled);

  nb::class_<RobotModel>(m, "RobotModel")
      .def(nb::init<const ModelSpec&>(), nb::arg("spec"))
      .def("copy", [](const RobotModel& self) { return RobotModel(self); })
      .def_prop_ro("nq", &RobotModel::nq)
      .def_prop_ro("name", &RobotModel::name)
      .def("has_frame", &RobotModel::has_frame)
      .def("frame", &RobotModel::frame)
      .def("chain_length_m", &RobotModel::chain_length_m)
      .def("aba", [](RobotModel& self, const VecN& q, const VecN& v, const VecN& tau) {
        VecN qdd;
        self.aba(q, v, tau, qdd);
        return Eigen::VectorXd(qdd);
      })
      .def("frame_motion", [](RobotModel& self, const VecN& q, const VecN& v, int frame) {
        ToolMotion t;
        self.frame_motion(q, v, frame, t);
        return nb::make_tuple(Eigen::Vector3d(t.p), Eigen::Matrix3d(t.R), Eigen::Vector3d(t.v), Eigen::Vector3d(t.w));
      })
      .def("set_frame_wrench", &RobotModel::set_frame_wrench)
      .def("clear_wrench", &RobotModel::clear_wrench)
      .def("kinetic_energy", &RobotModel::kinetic_energy)
      .def("potential_energy", &RobotModel::potential_energy)
      .def("kinematics", [](RobotModel& self, const VecN& q, int frame) {
        Vec3 p;
        Mat3 R;
        Mat6N J;
        self.kinematics(q, frame, p, R, J);
        return nb::make_tuple(Eigen::Vector3d(p), Eigen::Matrix3d(R), Eigen::MatrixXd(J));
      })
      .def("mass_matrix", [](RobotModel& self, const VecN& q) { return Eigen::MatrixXd(self.mass_matrix(q)); })
      .def("set_payload", &RobotModel::set_payload, nb::arg("frame"), nb::arg("mass_kg"), nb::arg("com_m"))
      .def("evaluate", [](RobotModel& self, const VecN& q, int frame, const SingularityPolicy& policy,
                          bool derivatives) {
        Coefficients c;
        {
          nb::gil_scoped_release release;
          self.evaluate(q, frame, policy, derivatives, c);
        }
        return coefficients_dict(c);
      }, nb::arg("q"), nb::arg("frame"), nb::arg("policy"), nb::arg("derivatives") = false)
      .def("evaluate_into", [](RobotModel& self, const VecN& q, int frame, const SingularityPolicy& policy,
                               bool derivatives, const std::vector<std::string>& fields,
                               nb::ndarray<double, nb::ndim<1>, nb::c_contig, nb::device::cpu> body) {
        Coefficients c;
        {
          nb::gil_scoped_release release;
          self.evaluate(q, frame, policy, derivatives, c);
        }
        write_body(c, fields, body.data(), body.shape(0));
      }, nb::arg("q"), nb::arg("frame"), nb::arg("policy"), nb::arg("derivatives"), nb::arg("fields"), nb::arg("body"),
         "the set at q written into a message body: the named fields in their order, row-major (the message's "
         "seq, cycle, t_eval_s and eval_time_s left to the caller)")
      .def("time_evaluate", [](RobotModel& self, const VecN& q, int frame, const SingularityPolicy& policy,
                               bool derivatives, int repeat) {
        // the C++ evaluation alone, without the conversion to Python (opspace bench)
        Coefficients c;
        nb::gil_scoped_release release;
        for (int i = 0; i < repeat; ++i) self.evaluate(q, frame, policy, derivatives, c);
      });

  m.def("read_coefficient_body", [](nb::ndarray<const double, nb::ndim<1>, nb::c_contig, nb::device::cpu> body, int n,
                                    const std::vector<std::string>& fields) {
    Coefficients c;
    read_body(body.data(), body.shape(0), n, fields, c);
    return coefficients_dict(c);
  }, nb::arg("body"), nb::arg("n"), nb::arg("fields"), "what the servo reads of a message body (its tests)");
  m.def("largest_eigenvalue_sym3", &largest_eigenvalue_sym3);
  m.def("inverse_with_singularities", [](const Eigen::MatrixXd& L_inv, const SingularityPolicy& policy) {
    if (L_inv.rows() == 3 && L_inv.cols() == 3) {
      Mat3 L, P;
      double r;
      int k;
      inverse_with_singularities<3>(Mat3(L_inv), policy, L, P, r, k);
      return nb::make_tuple(Eigen::MatrixXd(L), Eigen::MatrixXd(P), r, k);
    }
    if (L_inv.rows() == 6 && L_inv.cols() == 6) {
      Mat6 L, P;
      double r;
      int k;
      inverse_with_singularities<6>(Mat6(L_inv), policy, L, P, r, k);
      return nb::make_tuple(Eigen::MatrixXd(L), Eigen::MatrixXd(P), r, k);
    }
    throw nb::value_error("inverse_with_singularities: a 3x3 or 6x6 matrix");
  });
}
