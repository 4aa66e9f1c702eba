// Chordal initialisation of a pose graph (the twin of slc2/ops/posegraph_init.py, which states the method).
//
// Two sparse linear least-squares problems over the free nodes, each solved by one sparse Cholesky:
//   rotations     min sum w_ij |X_j - R_ij^T X_i|_F^2,  X_i = R_i^T relaxed, then projected onto SO(d)
//   translations  min sum v_ij |t_j - t_i - R_i t_ij|^2  (given those rotations)
// The fixed nodes keep their poses and enter as right-hand sides.
#include <Eigen/Core>
#include <Eigen/Geometry>
#include <Eigen/SVD>
#include <Eigen/SparseCholesky>
#include <cmath>
#include <stdexcept>
#include <string>
#include <vector>

#include "posegraph/posegraph.h"

namespace slc2 {
namespace posegraph {
namespace {

using RowMat = Eigen::Matrix<double, Eigen::Dynamic, Eigen::Dynamic, Eigen::RowMajor>;
using SpMat = Eigen::SparseMatrix<double>;

// Minimises sum_k w_k |x_j - A_k x_i - c_k|^2 over the free nodes' x (b x S each); `a` holds A_k (b x b,
// row-major per edge), `c` the offsets (b x S per edge), `x` the fixed nodes' values on input and every
// node's on output (N x b x S, row-major).
void normal_solve(const GraphView& g, int b, int s, const std::vector<double>& w, const std::vector<double>& a,
                  const std::vector<double>& c, const std::vector<int64_t>& index, int64_t num_free,
                  std::vector<double>& x) {
  const int64_t size = num_free * b;
  std::vector<Eigen::Triplet<double>> trip;
  trip.reserve(static_cast<size_t>(g.num_edges) * 4 * b * b);
  RowMat rhs = RowMat::Zero(size, s);
  for (int64_t k = 0; k < g.num_edges; ++k) {
    const int64_t i = g.edge_i[k], j = g.edge_j[k];
    const int64_t vi = index[i], vj = index[j];
    if (vi < 0 && vj < 0) continue;
    const double wk = w[k];
    Eigen::Map<const RowMat> A(a.data() + k * b * b, b, b);
    Eigen::Map<const RowMat> C(c.data() + k * b * s, b, s);
    // r0 = x_j(fixed or 0) - A x_i(fixed or 0) - c; J_j = I, J_i = -A.
    RowMat r0 = -C;
    if (vj < 0) r0 += Eigen::Map<const RowMat>(x.data() + j * b * s, b, s);
    if (vi < 0) r0 -= A * Eigen::Map<const RowMat>(x.data() + i * b * s, b, s);
    if (vj >= 0) {
      for (int r = 0; r < b; ++r) trip.emplace_back(vj * b + r, vj * b + r, wk);
      rhs.middleRows(vj * b, b) -= wk * r0;
    }
    if (vi >= 0) {
      const RowMat hii = wk * A.transpose() * A;
      for (int r = 0; r < b; ++r)
        for (int q = 0; q < b; ++q) trip.emplace_back(vi * b + r, vi * b + q, hii(r, q));
      rhs.middleRows(vi * b, b) += wk * A.transpose() * r0;
    }
    if (vi >= 0 && vj >= 0) {  // H_ij = -w A^T, H_ji = -w A
      for (int r = 0; r < b; ++r)
        for (int q = 0; q < b; ++q) {
          trip.emplace_back(vi * b + r, vj * b + q, -wk * A(q, r));
          trip.emplace_back(vj * b + q, vi * b + r, -wk * A(q, r));
        }
    }
  }
  SpMat h(size, size);
  h.setFromTriplets(trip.begin(), trip.end());
  Eigen::SimplicialLDLT<SpMat, Eigen::Lower> chol(h);
  if (chol.info() != Eigen::Success)
    throw std::runtime_error("chordal initialisation: the linear system is singular");
  const Eigen::MatrixXd sol = chol.solve(Eigen::MatrixXd(rhs));
  for (int64_t n = 0; n < g.num_nodes; ++n) {
    if (index[n] < 0) continue;
    Eigen::Map<RowMat>(x.data() + n * b * s, b, s) = sol.middleRows(index[n] * b, b);
  }
}

Eigen::Matrix3d quat_rotation(const double* q) {  // xyzw, normalised here
  return Eigen::Quaterniond(q[3], q[0], q[1], q[2]).normalized().toRotationMatrix();
}

Eigen::Matrix2d planar_rotation(double th) {
  Eigen::Matrix2d r;
  r << std::cos(th), -std::sin(th), std::sin(th), std::cos(th);
  return r;
}

}  // namespace

void chordal_initialize(const GraphView& g, double* poses, const int64_t* fixed, int64_t num_fixed) {
  const int64_t n = g.num_nodes, m = g.num_edges;
  const int d = g.planar ? 2 : 3, ps = pose_size(g), rd = residual_size(g);
  std::vector<int64_t> index(n, 0);
  for (int64_t f = 0; f < num_fixed; ++f) {
    if (fixed[f] < 0 || fixed[f] >= n)
      throw std::invalid_argument("slc2: fixed node " + std::to_string(fixed[f]) + " is outside [0, " +
                                  std::to_string(n) + ")");
    index[fixed[f]] = -1;
  }
  if (num_fixed == 0) throw std::invalid_argument("slc2: chordal initialisation needs a fixed node");
  int64_t num_free = 0;
  for (int64_t k = 0; k < n; ++k)
    if (index[k] >= 0) index[k] = num_free++;
  if (num_free == 0 || m == 0) return;

  // Weights: mean diagonal of each edge's rotation / translation information block.
  std::vector<double> w_rot(m), w_t(m);
  for (int64_t k = 0; k < m; ++k) {
    const double* info = g.information + k * rd * rd;
    double sr = 0.0, st = 0.0;
    for (int r = 0; r < rd; ++r) (r < d ? st : sr) += info[r * rd + r];
    w_rot[k] = sr / (rd - d);
    w_t[k] = st / d;
  }

  // Rotations: A_k = R_ij^T; unknowns X_i = R_i^T (3 columns), or its first column (cos, -sin) in 2-D.
  const int s_rot = g.planar ? 1 : 3;
  std::vector<double> a(m * d * d), c(m * d * s_rot, 0.0), x(n * d * s_rot, 0.0);
  std::vector<Eigen::MatrixXd> rot_fixed(n);
  for (int64_t k = 0; k < m; ++k) {
    const double* z = g.measurements + k * ps;
    Eigen::MatrixXd rij = g.planar ? Eigen::MatrixXd(planar_rotation(z[2])) : Eigen::MatrixXd(quat_rotation(z + 3));
    Eigen::Map<RowMat>(a.data() + k * d * d, d, d) = rij.transpose();
  }
  for (int64_t k = 0; k < n; ++k) {
    if (index[k] >= 0) continue;
    const double* p = poses + k * ps;
    const Eigen::MatrixXd r = g.planar ? Eigen::MatrixXd(planar_rotation(p[2])) : Eigen::MatrixXd(quat_rotation(p + 3));
    Eigen::Map<RowMat>(x.data() + k * d * s_rot, d, s_rot) = r.transpose().leftCols(s_rot);
  }
  normal_solve(g, d, s_rot, w_rot, a, c, index, num_free, x);

  std::vector<double> rot(n * d * d);  // row-major R_i of every node (fixed ones: their own)
  for (int64_t k = 0; k < n; ++k) {
    Eigen::Map<RowMat> out(rot.data() + k * d * d, d, d);
    double* p = poses + k * ps;
    if (index[k] < 0) {
      out = g.planar ? Eigen::MatrixXd(planar_rotation(p[2])) : Eigen::MatrixXd(quat_rotation(p + 3));
      continue;
    }
    const double* xk = x.data() + k * d * s_rot;
    if (g.planar) {
      p[2] = std::atan2(-xk[1], xk[0]);
      out = planar_rotation(p[2]);
    } else {
      const Eigen::Matrix3d xt = Eigen::Map<const Eigen::Matrix<double, 3, 3, Eigen::RowMajor>>(xk).transpose();
      Eigen::JacobiSVD<Eigen::Matrix3d> svd(xt, Eigen::ComputeFullU | Eigen::ComputeFullV);
      Eigen::Matrix3d u = svd.matrixU();
      if ((u * svd.matrixV().transpose()).determinant() < 0) u.col(2) *= -1.0;
      const Eigen::Matrix3d r = u * svd.matrixV().transpose();
      out = r;
      Eigen::Quaterniond q(r);
      q.normalize();
      if (q.w() < 0) q.coeffs() *= -1.0;
      p[3] = q.x();
      p[4] = q.y();
      p[5] = q.z();
      p[6] = q.w();
    }
  }

  // Translations: one scalar unknown per node, d right-hand sides; c_k = R_i t_ij.
  std::vector<double> ones(m, 1.0), ct(m * d), xt(n * d, 0.0);
  for (int64_t k = 0; k < m; ++k) {
    Eigen::Map<const RowMat> ri(rot.data() + g.edge_i[k] * d * d, d, d);
    Eigen::Map<const Eigen::VectorXd> tij(g.measurements + k * ps, d);
    Eigen::Map<Eigen::VectorXd>(ct.data() + k * d, d) = ri * tij;
  }
  for (int64_t k = 0; k < n; ++k)
    if (index[k] < 0)
      for (int r = 0; r < d; ++r) xt[k * d + r] = poses[k * ps + r];
  normal_solve(g, 1, d, w_t, ones, ct, index, num_free, xt);
  for (int64_t k = 0; k < n; ++k)
    if (index[k] >= 0)
      for (int r = 0; r < d; ++r) poses[k * ps + r] = xt[k * d + r];
}

}  // namespace posegraph
}  // namespace slc2
