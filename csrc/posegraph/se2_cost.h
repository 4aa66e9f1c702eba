// SE(2) edge residual of the planar pose graph (defined in posegraph.h): analytic and autodiff flavours.
#pragma once

#include <ceres/ceres.h>

#include <Eigen/Core>
#include <cmath>

namespace slc2 {
namespace posegraph {

// Per-edge constants of a planar edge.
struct EdgeData2 {
  Eigen::Vector2d pz;
  double theta_z = 0.0;
  Eigen::Matrix<double, 3, 3, Eigen::RowMajor> u;  // upper Cholesky factor, Omega = U^T U
};

// theta - 2 pi round(theta / 2 pi): the representative in [-pi, pi] that g2o and GTSAM use.
inline double wrap_angle(double theta) { return theta - 2.0 * M_PI * std::floor((theta + M_PI) / (2.0 * M_PI)); }

class Edge2Analytic final : public ceres::SizedCostFunction<3, 3, 3> {
 public:
  explicit Edge2Analytic(const EdgeData2& d) : d_(d), cz_(std::cos(d.theta_z)), sz_(std::sin(d.theta_z)) {}

  bool Evaluate(double const* const* x, double* residuals, double** jac) const override {
    const double* a = x[0];
    const double* b = x[1];
    const double ci = std::cos(a[2]), si = std::sin(a[2]);
    const double dx = b[0] - a[0], dy = b[1] - a[1];
    // q = R_i^T (p_j - p_i), then e_t = R_z^T (q - p_z).
    const double qx = ci * dx + si * dy, qy = -si * dx + ci * dy;
    const double ux = qx - d_.pz.x(), uy = qy - d_.pz.y();
    Eigen::Vector3d e(cz_ * ux + sz_ * uy, -sz_ * ux + cz_ * uy, wrap_angle(b[2] - a[2] - d_.theta_z));
    Eigen::Map<Eigen::Vector3d> res(residuals);
    res = d_.u * e;
    if (jac == nullptr) return true;
    // R_z^T R_i^T = R(theta_i + theta_z)^T; d(R_i^T d)/d theta_i = (q_y, -q_x).
    const double c = std::cos(a[2] + d_.theta_z), s = std::sin(a[2] + d_.theta_z);
    Eigen::Matrix3d jb;
    jb << c, s, 0.0, -s, c, 0.0, 0.0, 0.0, 1.0;
    if (jac[0]) {
      Eigen::Matrix3d ja = -jb;
      ja(0, 2) = cz_ * qy - sz_ * qx;
      ja(1, 2) = -sz_ * qy - cz_ * qx;
      Eigen::Map<Eigen::Matrix<double, 3, 3, Eigen::RowMajor>> out(jac[0]);
      out = d_.u * ja;
    }
    if (jac[1]) {
      Eigen::Map<Eigen::Matrix<double, 3, 3, Eigen::RowMajor>> out(jac[1]);
      out = d_.u * jb;
    }
    return true;
  }

 private:
  EdgeData2 d_;
  double cz_, sz_;
};

struct Edge2Autodiff {
  explicit Edge2Autodiff(const EdgeData2& d) : d_(d) {}

  template <typename T>
  bool operator()(const T* a, const T* b, T* r) const {
    using std::atan2, std::cos, std::sin;
    const T ci = cos(a[2]), si = sin(a[2]);
    const T dx = b[0] - a[0], dy = b[1] - a[1];
    const T ux = ci * dx + si * dy - d_.pz.x(), uy = -si * dx + ci * dy - d_.pz.y();
    const double cz = std::cos(d_.theta_z), sz = std::sin(d_.theta_z);
    const T dth = b[2] - a[2] - d_.theta_z;
    const Eigen::Matrix<T, 3, 1> e(cz * ux + sz * uy, -sz * ux + cz * uy, atan2(sin(dth), cos(dth)));
    Eigen::Map<Eigen::Matrix<T, 3, 1>> res(r);
    res = d_.u.template cast<T>() * e;
    return true;
  }

  EdgeData2 d_;
};

}  // namespace posegraph
}  // namespace slc2
