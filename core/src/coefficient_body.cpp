#include "opspace/coefficient_body.hpp"

#include <algorithm>
#include <stdexcept>

namespace opspace {

namespace {

bool is_scalar_of_the_message(const std::string& f) {
  return f == "seq" || f == "cycle" || f == "t_eval_s" || f == "eval_time_s";
}

class Cursor {
 public:
  Cursor(size_t size) : left_(size) {}
  size_t take(size_t k) {
    if (left_ < k) throw std::invalid_argument("coefficient message body: too short for its fields");
    left_ -= k;
    const size_t at = at_;
    at_ += k;
    return at;
  }
  void done() const {
    if (left_) throw std::invalid_argument("coefficient message body: longer than its fields");
  }

 private:
  size_t left_, at_ = 0;
};

template <class M>
void put(const Eigen::MatrixBase<M>& m, double* out, Cursor& k) {
  double* p = out + k.take(static_cast<size_t>(m.size()));
  for (Eigen::Index r = 0; r < m.rows(); ++r)
    for (Eigen::Index c = 0; c < m.cols(); ++c) *p++ = m(r, c);
}

template <class M>
void get(const double* in, Cursor& k, Eigen::Index rows, Eigen::Index cols, M& m) {
  const double* p = in + k.take(static_cast<size_t>(rows * cols));
  m.resize(rows, cols);
  for (Eigen::Index r = 0; r < rows; ++r)
    for (Eigen::Index c = 0; c < cols; ++c) m(r, c) = *p++;
}

[[noreturn]] void unknown(const std::string& f) {
  throw std::invalid_argument("coefficient message: no field " + f + " in a coefficient set");
}

}  // namespace

void write_body(const Coefficients& c, const std::vector<std::string>& fields, double* out, size_t size) {
  const int n = c.n;
  Cursor k(size);
  for (const std::string& f : fields) {
    if (is_scalar_of_the_message(f)) k.take(1);
    else if (f == "q_rad") put(c.q.transpose(), out, k);
    else if (f == "p_WE_m") put(c.p_WE.transpose(), out, k);
    else if (f == "R_WE") put(c.R_WE, out, k);
    else if (f == "J6") put(c.J6, out, k);
    else if (f == "Lambda6") put(c.Lambda6, out, k);
    else if (f == "P6") put(c.P6, out, k);
    else if (f == "B6") put(c.B6, out, k);
    else if (f == "C6") put(c.C6, out, k);
    else if (f == "Lambda3") put(c.Lambda3, out, k);
    else if (f == "P3") put(c.P3, out, k);
    else if (f == "B3") put(c.B3, out, k);
    else if (f == "C3") put(c.C3, out, k);
    else if (f == "Bj") put(c.Bj, out, k);
    else if (f == "Cj") put(c.Cj, out, k);
    else if (f == "g_Nm") put(c.g.transpose(), out, k);
    else if (f == "A") put(c.A, out, k);
    else if (f == "A_inv") put(c.A_inv, out, k);
    else if (f == "sigma_min6") out[k.take(1)] = c.sigma_min6;
    else if (f == "singular_dims6") out[k.take(1)] = static_cast<double>(c.singular_dims6);
    else if (f == "grad_log_w6") put(c.grad_log_w6.transpose(), out, k);
    else if (f == "dJ") {
      if (!c.has_derivatives) {  // all zeros: not evaluated
        double* p = out + k.take(static_cast<size_t>(n) * 6 * n);
        std::fill(p, p + static_cast<size_t>(n) * 6 * n, 0.0);
      }
      for (int i = 0; c.has_derivatives && i < n; ++i) put(c.dJ[i], out, k);
    } else if (f == "dg") {
      if (c.has_derivatives) {
        put(c.dg, out, k);
      } else {
        double* p = out + k.take(static_cast<size_t>(n) * n);
        std::fill(p, p + static_cast<size_t>(n) * n, 0.0);
      }
    } else {
      unknown(f);
    }
  }
  k.done();
}

void read_body(const double* in, size_t size, int n, const std::vector<std::string>& fields, Coefficients& c) {
  if (n < 1 || n > kMaxJoints) throw std::invalid_argument("coefficient message: 1 to 8 joints");
  const int p = pairs_of(n);
  c.n = n;
  bool derivatives = false;
  Cursor k(size);
  for (const std::string& f : fields) {
    if (is_scalar_of_the_message(f)) k.take(1);
    else if (f == "q_rad") get(in, k, n, 1, c.q);
    else if (f == "p_WE_m") get(in, k, 3, 1, c.p_WE);
    else if (f == "R_WE") get(in, k, 3, 3, c.R_WE);
    else if (f == "J6") get(in, k, 6, n, c.J6);
    else if (f == "Lambda6") get(in, k, 6, 6, c.Lambda6);
    else if (f == "P6") get(in, k, 6, 6, c.P6);
    else if (f == "B6") get(in, k, n, p, c.B6);
    else if (f == "C6") get(in, k, n, n, c.C6);
    else if (f == "Lambda3") get(in, k, 3, 3, c.Lambda3);
    else if (f == "P3") get(in, k, 3, 3, c.P3);
    else if (f == "B3") get(in, k, n, p, c.B3);
    else if (f == "C3") get(in, k, n, n, c.C3);
    else if (f == "Bj") get(in, k, n, p, c.Bj);
    else if (f == "Cj") get(in, k, n, n, c.Cj);
    else if (f == "g_Nm") get(in, k, n, 1, c.g);
    else if (f == "A") get(in, k, n, n, c.A);
    else if (f == "A_inv") get(in, k, n, n, c.A_inv);
    else if (f == "sigma_min6") c.sigma_min6 = in[k.take(1)];
    else if (f == "singular_dims6") c.singular_dims6 = static_cast<int>(in[k.take(1)]);
    else if (f == "grad_log_w6") get(in, k, n, 1, c.grad_log_w6);
    else if (f == "dJ") {
      for (int i = 0; i < n; ++i) get(in, k, 6, n, c.dJ[i]);
      for (int i = 0; i < n && !derivatives; ++i) derivatives = !c.dJ[i].isZero(0.0);
    } else if (f == "dg") {
      get(in, k, n, n, c.dg);
    } else {
      unknown(f);
    }
  }
  k.done();
  c.has_derivatives = derivatives;
}

}  // namespace opspace
