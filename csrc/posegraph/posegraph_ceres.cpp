// Ceres core of the SE(3) pose-graph optimiser; the residual is defined in posegraph.h.
#include "posegraph/posegraph.h"

#include <ceres/ceres.h>
#include <glog/logging.h>

#include <Eigen/Cholesky>
#include <Eigen/Core>
#include <Eigen/Geometry>
#include <algorithm>
#include <chrono>
#include <cmath>
#include <memory>
#include <mutex>
#include <sstream>
#include <stdexcept>
#include <vector>

#include "posegraph/se2_cost.h"

namespace slc2 {
namespace posegraph {
namespace {

using Mat3 = Eigen::Matrix3d;
using Mat6 = Eigen::Matrix<double, 6, 6, Eigen::RowMajor>;
using Vec3 = Eigen::Vector3d;
using Quat = Eigen::Quaterniond;

Mat3 skew(const Vec3& v) {
  Mat3 s;
  s << 0, -v.z(), v.y(), v.z(), 0, -v.x(), -v.y(), v.x(), 0;
  return s;
}

// Matrix of q (x) . acting on the xyzw coefficient vector of the right factor.
Eigen::Matrix4d left_mult(const Quat& a) {
  Eigen::Matrix4d m;
  m.topLeftCorner<3, 3>() = a.w() * Mat3::Identity() + skew(a.vec());
  m.topRightCorner<3, 1>() = a.vec();
  m.bottomLeftCorner<1, 3>() = -a.vec().transpose();
  m(3, 3) = a.w();
  return m;
}

// Matrix of . (x) b acting on the xyzw coefficient vector of the left factor.
Eigen::Matrix4d right_mult(const Quat& b) {
  Eigen::Matrix4d m;
  m.topLeftCorner<3, 3>() = b.w() * Mat3::Identity() - skew(b.vec());
  m.topRightCorner<3, 1>() = b.vec();
  m.bottomLeftCorner<1, 3>() = -b.vec().transpose();
  m(3, 3) = b.w();
  return m;
}

// Per-edge constants shared by both Jacobian flavours.
struct EdgeData {
  Vec3 pz;
  Quat qz_conj;
  Mat3 rz_t;
  Mat6 u;  // upper Cholesky factor, Omega = U^T U
};

// Analytic Jacobians with respect to the ambient (x, y, z, w) quaternion coordinates; Ceres multiplies
// them by EigenQuaternionManifold's PlusJacobian. Derivatives are those of the unit-quaternion formulas,
// which agree with the true function along the sphere, the only directions the manifold uses.
class EdgeAnalytic final : public ceres::SizedCostFunction<6, 7, 7> {
 public:
  explicit EdgeAnalytic(const EdgeData& d) : d_(d) {}

  bool Evaluate(double const* const* x, double* residuals, double** jac) const override {
    const Eigen::Map<const Vec3> pi(x[0]), pj(x[1]);
    const Eigen::Map<const Quat> qi(x[0] + 3), qj(x[1] + 3);
    const Vec3 delta = pj - pi;
    const Mat3 ri_t = qi.toRotationMatrix().transpose();
    const Vec3 a = ri_t * delta;
    const Quat qzi = d_.qz_conj * qi.conjugate();
    const Quat qe = qzi * qj;
    Eigen::Matrix<double, 6, 1> e;
    e.head<3>() = d_.rz_t * (a - d_.pz);  // R_z^T (p_ij - p_z)
    // q and -q are one rotation: the sign making w >= 0 gives the error 2 sin(theta/2) axis with
    // theta in [0, pi], so the cost does not depend on the signs of the stored quaternions.
    const double sgn = qe.w() < 0.0 ? -1.0 : 1.0;
    e.tail<3>() = 2.0 * sgn * qe.vec();
    Eigen::Map<Eigen::Matrix<double, 6, 1>> res(residuals);
    res = d_.u * e;
    if (jac == nullptr) return true;

    const Mat3 rzri = d_.rz_t * ri_t;
    // One 7-vector block per pose (t, q): columns 0-2 translation, 3-6 the ambient quaternion.
    if (jac[0]) {
      // d(R(q)^T v)/d(u, w) for q = (u, w): R^T v = v - 2w (u x v) + 2 u x (u x v).
      const Vec3 u = qi.vec();
      const double w = qi.w();
      Eigen::Matrix<double, 3, 4> drt;
      drt.leftCols<3>() = 2.0 * w * skew(delta) +
                          2.0 * (u.dot(delta) * Mat3::Identity() + u * delta.transpose() - 2.0 * delta * u.transpose());
      drt.col(3) = -2.0 * u.cross(delta);
      Eigen::Matrix4d m = left_mult(d_.qz_conj) * right_mult(qj);
      m.leftCols<3>() *= -1.0;  // conjugation of q_i
      Eigen::Matrix<double, 6, 7> j = Eigen::Matrix<double, 6, 7>::Zero();
      j.topLeftCorner<3, 3>() = -rzri;
      j.topRightCorner<3, 4>() = d_.rz_t * drt;
      j.bottomRightCorner<3, 4>() = 2.0 * sgn * m.topRows<3>();
      Eigen::Map<Eigen::Matrix<double, 6, 7, Eigen::RowMajor>> out(jac[0]);
      out = d_.u * j;
    }
    if (jac[1]) {
      Eigen::Matrix<double, 6, 7> j = Eigen::Matrix<double, 6, 7>::Zero();
      j.topLeftCorner<3, 3>() = rzri;
      j.bottomRightCorner<3, 4>() = 2.0 * sgn * left_mult(qzi).topRows<3>();
      Eigen::Map<Eigen::Matrix<double, 6, 7, Eigen::RowMajor>> out(jac[1]);
      out = d_.u * j;
    }
    return true;
  }

 private:
  EdgeData d_;
};

// The same residual through ceres::AutoDiffCostFunction (kept for the Jacobian-speed comparison).
struct EdgeAutodiff {
  explicit EdgeAutodiff(const EdgeData& d) : d_(d) {}

  template <typename T>
  bool operator()(const T* ti, const T* tj, T* r) const {
    using V3 = Eigen::Matrix<T, 3, 1>;
    const Eigen::Map<const V3> pi(ti), pj(tj);
    const Eigen::Map<const Eigen::Quaternion<T>> qi(ti + 3), qj(tj + 3);
    const Eigen::Quaternion<T> qi_c = qi.conjugate();
    const Eigen::Quaternion<T> qzc = d_.qz_conj.template cast<T>();
    const V3 pij = qi_c * (pj - pi);
    const Eigen::Quaternion<T> qe = qzc * (qi_c * qj);
    Eigen::Matrix<T, 6, 1> e;
    e.template head<3>() = qzc * (pij - d_.pz.template cast<T>());
    e.template tail<3>() = (qe.w() < T(0.0) ? T(-2.0) : T(2.0)) * qe.vec();
    Eigen::Map<Eigen::Matrix<T, 6, 1>> res(r);
    res = d_.u.template cast<T>() * e;
    return true;
  }

  EdgeData d_;
};

// A pose is one 7-vector block: fewer, larger blocks make Ceres' block-sparse J^T J cheaper to build.
using PoseManifold = ceres::ProductManifold<ceres::EuclideanManifold<3>, ceres::EigenQuaternionManifold>;

struct Built {
  std::unique_ptr<ceres::Problem> problem;
  std::unique_ptr<ceres::LossFunction> loss;
  std::unique_ptr<ceres::Manifold> manifold;
};

std::string bad(const std::string& what) { return "posegraph: " + what; }

void check_graph(const GraphView& g) {
  if (g.num_nodes <= 0) throw std::invalid_argument(bad("the graph has no nodes"));
  for (int64_t k = 0; k < g.num_edges; ++k) {
    const int64_t i = g.edge_i[k], j = g.edge_j[k];
    if (i < 0 || i >= g.num_nodes || j < 0 || j >= g.num_nodes) {
      std::ostringstream msg;
      msg << "edge " << k << " (" << i << " -> " << j << ") has a node index outside [0, " << g.num_nodes << ")";
      throw std::invalid_argument(bad(msg.str()));
    }
    if (i == j) throw std::invalid_argument(bad("edge " + std::to_string(k) + " connects node " + std::to_string(i) + " to itself"));
    if (g.kinds[k] != 0 && g.kinds[k] != 1)
      throw std::invalid_argument(bad("edge " + std::to_string(k) + " has kind " + std::to_string(int(g.kinds[k])) + " (0 odometry, 1 loop)"));
  }
}

// Upper Cholesky factor U (Omega = U^T U) of edge k's D x D row-major information matrix.
template <int D>
Eigen::Matrix<double, D, D, Eigen::RowMajor> upper_factor(const double* info, int64_t k) {
  const Eigen::Map<const Eigen::Matrix<double, D, D, Eigen::RowMajor>> omega(info);
  if (!omega.allFinite() || (omega - omega.transpose()).cwiseAbs().maxCoeff() > 1e-9 * (1.0 + omega.cwiseAbs().maxCoeff()))
    throw std::invalid_argument(bad("edge " + std::to_string(k) + ": information matrix is not finite and symmetric"));
  const Eigen::LLT<Eigen::Matrix<double, D, D>> llt(omega.transpose());
  if (llt.info() != Eigen::Success)
    throw std::invalid_argument(bad("edge " + std::to_string(k) + ": information matrix is not positive definite"));
  return llt.matrixU();
}

EdgeData edge_data(const GraphView& g, int64_t k) {
  EdgeData d;
  const double* z = g.measurements + 7 * k;
  d.pz = Vec3(z[0], z[1], z[2]);
  Quat qz(z[6], z[3], z[4], z[5]);
  const double n = qz.norm();
  if (!(n > 1e-12) || !std::isfinite(n)) throw std::invalid_argument(bad("edge " + std::to_string(k) + " has a zero or non-finite measurement quaternion"));
  qz.coeffs() /= n;
  d.qz_conj = qz.conjugate();
  d.rz_t = qz.toRotationMatrix().transpose();
  d.u = upper_factor<6>(g.information + 36 * k, k);
  return d;
}

EdgeData2 edge_data2(const GraphView& g, int64_t k) {
  EdgeData2 d;
  const double* z = g.measurements + 3 * k;
  d.pz = Eigen::Vector2d(z[0], z[1]);
  d.theta_z = z[2];
  d.u = upper_factor<3>(g.information + 9 * k, k);
  return d;
}

void check_poses(const GraphView& g, double* poses) {
  const int ps = pose_size(g);
  for (int64_t n = 0; n < g.num_nodes; ++n) {
    double* p = poses + ps * n;
    if (g.planar) {
      if (!Eigen::Map<Vec3>(p).allFinite()) throw std::invalid_argument(bad("node " + std::to_string(n) + " has a non-finite pose"));
      continue;
    }
    Eigen::Map<Eigen::Vector4d> q(p + 3);
    const double norm = q.norm();
    if (!(norm > 1e-12) || !std::isfinite(norm) || !Eigen::Map<Vec3>(p).allFinite())
      throw std::invalid_argument(bad("node " + std::to_string(n) + " has a non-finite pose or zero quaternion"));
    q /= norm;
  }
}

// Ceres reports problems through glog; without initialisation glog prefixes a warning and dumps every
// message to stderr. Initialised once, then its threshold follows `verbose` per call.
void configure_logging(bool verbose) {
  static std::once_flag once;
  std::call_once(once, [] {
    if (!google::IsGoogleLoggingInitialized()) google::InitGoogleLogging("slc2");
    FLAGS_logtostderr = true;
  });
  FLAGS_minloglevel = verbose ? google::GLOG_INFO : google::GLOG_FATAL;
  FLAGS_v = verbose ? 1 : 0;
}

// See SolveOptions::extrapolated_stop.
class ExtrapolatedStop final : public ceres::IterationCallback {
 public:
  explicit ExtrapolatedStop(double tol) : tol_(tol) {}

  ceres::CallbackReturnType operator()(const ceres::IterationSummary& s) override {
    if (s.iteration == 0 || !s.step_is_successful || !(s.cost_change > 0.0)) return ceres::SOLVER_CONTINUE;
    const double d = s.cost_change, prev = previous_;
    previous_ = d;
    // d <= prev: decreases shrinking; otherwise d^2 / prev > d and nothing is extrapolated.
    if (prev > 0.0 && d <= prev && d * (d / prev) <= tol_ * s.cost) {
      stopped = true;
      return ceres::SOLVER_TERMINATE_SUCCESSFULLY;
    }
    return ceres::SOLVER_CONTINUE;
  }

  bool stopped = false;

 private:
  double tol_;
  double previous_ = 0.0;
};

// Builds the problem over `poses` (normalising its quaternions in place).
Built build(const GraphView& g, double* poses, const SolveOptions& opt) {
  check_graph(g);
  check_poses(g, poses);
  Built b;
  if (opt.robust == "huber") {
    b.loss = std::make_unique<ceres::HuberLoss>(opt.robust_scale);
  } else if (opt.robust == "cauchy") {
    b.loss = std::make_unique<ceres::CauchyLoss>(opt.robust_scale);
  } else if (opt.robust != "none") {
    throw std::invalid_argument(bad("unknown robust loss '" + opt.robust + "' (none, huber, cauchy)"));
  }
  if (b.loss && !(opt.robust_scale > 0.0)) throw std::invalid_argument(bad("robust_scale must be > 0"));
  if (opt.jacobian != "analytic" && opt.jacobian != "autodiff")
    throw std::invalid_argument(bad("unknown jacobian '" + opt.jacobian + "' (analytic, autodiff)"));

  ceres::Problem::Options po;
  po.loss_function_ownership = ceres::DO_NOT_TAKE_OWNERSHIP;
  po.manifold_ownership = ceres::DO_NOT_TAKE_OWNERSHIP;
  // The residual blocks are built once here; Ceres need not guard against later removal.
  po.enable_fast_removal = false;
  b.problem = std::make_unique<ceres::Problem>(po);
  b.manifold = std::make_unique<PoseManifold>(ceres::EuclideanManifold<3>{}, ceres::EigenQuaternionManifold{});
  const int ps = pose_size(g);
  const bool analytic = opt.jacobian == "analytic";
  for (int64_t k = 0; k < g.num_edges; ++k) {
    ceres::CostFunction* cf;
    if (g.planar) {
      const EdgeData2 d = edge_data2(g, k);
      cf = analytic ? static_cast<ceres::CostFunction*>(new Edge2Analytic(d))
                    : new ceres::AutoDiffCostFunction<Edge2Autodiff, 3, 3, 3>(new Edge2Autodiff(d));
    } else {
      const EdgeData d = edge_data(g, k);
      cf = analytic ? static_cast<ceres::CostFunction*>(new EdgeAnalytic(d))
                    : new ceres::AutoDiffCostFunction<EdgeAutodiff, 6, 7, 7>(new EdgeAutodiff(d));
    }
    double* ti = poses + ps * g.edge_i[k];
    double* tj = poses + ps * g.edge_j[k];
    b.problem->AddResidualBlock(cf, g.kinds[k] == 1 ? b.loss.get() : nullptr, ti, tj);
  }
  if (g.planar) return b;  // (x, y, theta) is Euclidean: the residual wraps the angle
  for (int64_t n = 0; n < g.num_nodes; ++n) {
    double* t = poses + 7 * n;
    if (b.problem->HasParameterBlock(t)) b.problem->SetManifold(t, b.manifold.get());
  }
  return b;
}

}  // namespace

SolveSummary solve(const GraphView& g, double* poses, const int64_t* fixed, int64_t num_fixed,
                   const SolveOptions& opt) {
  Built b = build(g, poses, opt);
  for (int64_t f = 0; f < num_fixed; ++f) {
    if (fixed[f] < 0 || fixed[f] >= g.num_nodes)
      throw std::invalid_argument(bad("fixed node " + std::to_string(fixed[f]) + " is outside [0, " + std::to_string(g.num_nodes) + ")"));
    double* t = poses + pose_size(g) * fixed[f];
    if (b.problem->HasParameterBlock(t)) {
      b.problem->SetParameterBlockConstant(t);
    }
  }

  configure_logging(opt.verbose);
  double input_cost = 0.0, init_seconds = 0.0;
  if (opt.initialization == "chordal") {
    // Ceres reads the parameter blocks when Solve starts: initialising them in place now is enough.
    b.problem->Evaluate(ceres::Problem::EvaluateOptions(), &input_cost, nullptr, nullptr, nullptr);
    const auto t0 = std::chrono::steady_clock::now();
    chordal_initialize(g, poses, fixed, num_fixed);
    init_seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  } else if (opt.initialization != "none") {
    throw std::invalid_argument(bad("unknown initialization '" + opt.initialization + "' (none, chordal)"));
  }
  ceres::Solver::Options so;
  so.minimizer_type = ceres::TRUST_REGION;
  if (opt.strategy == "levenberg_marquardt") {
    so.trust_region_strategy_type = ceres::LEVENBERG_MARQUARDT;
  } else if (opt.strategy == "dogleg") {
    so.trust_region_strategy_type = ceres::DOGLEG;
  } else {
    throw std::invalid_argument(bad("unknown strategy '" + opt.strategy + "' (levenberg_marquardt, dogleg)"));
  }
  if (!(opt.initial_trust_region_radius > 0.0) || !std::isfinite(opt.initial_trust_region_radius))
    throw std::invalid_argument(bad("initial_trust_region_radius must be finite and > 0"));
  so.initial_trust_region_radius = opt.initial_trust_region_radius;
  so.max_trust_region_radius = std::max(so.max_trust_region_radius, opt.initial_trust_region_radius);
  so.linear_solver_type = ceres::SPARSE_NORMAL_CHOLESKY;
  ceres::SparseLinearAlgebraLibraryType lib;
  if (opt.sparse_library == "auto") {
    lib = ceres::IsSparseLinearAlgebraLibraryTypeAvailable(ceres::SUITE_SPARSE) ? ceres::SUITE_SPARSE : ceres::EIGEN_SPARSE;
  } else if (opt.sparse_library == "suitesparse") {
    lib = ceres::SUITE_SPARSE;
  } else if (opt.sparse_library == "eigen") {
    lib = ceres::EIGEN_SPARSE;
  } else {
    throw std::invalid_argument(bad("unknown sparse_library '" + opt.sparse_library + "' (auto, suitesparse, eigen)"));
  }
  if (!ceres::IsSparseLinearAlgebraLibraryTypeAvailable(lib))
    throw std::invalid_argument(bad("sparse library '" + opt.sparse_library + "' is not available in this Ceres build"));
  so.sparse_linear_algebra_library_type = lib;
  // Supernodal CHOLMOD with post-ordering: ~20% less CPU per solve on sphere2500 (benchmarks/RESULTS.md).
  so.use_postordering = opt.use_postordering;
  so.max_num_iterations = opt.max_iterations;
  so.num_threads = opt.num_threads > 0 ? opt.num_threads : 1;
  so.function_tolerance = opt.function_tolerance;
  so.gradient_tolerance = opt.gradient_tolerance;
  so.parameter_tolerance = opt.parameter_tolerance;
  so.minimizer_progress_to_stdout = false;  // stdout carries the CLI's JSON; progress goes to glog (stderr)
  so.logging_type = opt.verbose ? ceres::PER_MINIMIZER_ITERATION : ceres::SILENT;

  ExtrapolatedStop stop(opt.function_tolerance);
  if (opt.extrapolated_stop) so.callbacks.push_back(&stop);

  ceres::Solver::Summary sum;
  ceres::Solve(so, b.problem.get(), &sum);

  SolveSummary out;
  out.initial_cost = opt.initialization == "chordal" ? input_cost : sum.initial_cost;
  out.initialization_seconds = init_seconds;
  out.final_cost = sum.final_cost;
  // Ceres reports -1 steps when it has nothing to optimise (no edges, or every node fixed).
  out.successful_steps = std::max(0, sum.num_successful_steps);
  // Minimizer iterations after Ceres' iteration 0 (the initial evaluation, which Ceres counts as a
  // successful step): one linear solve each.
  out.iterations = std::max(0, static_cast<int>(sum.iterations.size()) - 1);
  out.seconds = sum.total_time_in_seconds;
  out.linear_solver_seconds = sum.linear_solver_time_in_seconds;
  out.jacobian_seconds = sum.jacobian_evaluation_time_in_seconds + sum.residual_evaluation_time_in_seconds;
  out.preprocessor_seconds = sum.preprocessor_time_in_seconds;
  // The extrapolated stop ends the run through the callback (USER_SUCCESS): a convergence test like Ceres' own.
  out.termination = stop.stopped ? "CONVERGENCE" : ceres::TerminationTypeToString(sum.termination_type);
  out.message = stop.stopped ? "Function tolerance reached by extrapolation: the next decrease predicted from "
                                "the last two accepted steps is below function_tolerance * cost" : sum.message;
  out.usable = sum.IsSolutionUsable();
  out.sparse_library = ceres::SparseLinearAlgebraLibraryTypeToString(lib);
  if (g.num_edges == 0) {  // Ceres reports nothing for an empty problem.
    out.termination = "CONVERGENCE";
    out.usable = true;
  }
  return out;
}

double evaluate(const GraphView& g, const double* poses, const SolveOptions& opt, double* residuals) {
  configure_logging(opt.verbose);
  std::vector<double> copy(poses, poses + pose_size(g) * g.num_nodes);
  Built b = build(g, copy.data(), opt);
  if (g.num_edges == 0) return 0.0;
  double cost = 0.0;
  std::vector<double> r;
  ceres::Problem::EvaluateOptions eo;
  eo.apply_loss_function = true;
  b.problem->Evaluate(eo, &cost, residuals ? &r : nullptr, nullptr, nullptr);
  if (residuals) std::copy(r.begin(), r.end(), residuals);
  return cost;
}

namespace {

// Largest |a - b| over the residuals and Jacobians of two cost functions of R residuals and 2 blocks of P.
template <int R, int P>
void compare_edge(const ceres::CostFunction& a, const ceres::CostFunction& b, const double* const* params,
                  double* worst, double* scale) {
  double ra[R], rb[R], ja[2][R * P], jb[2][R * P];
  double* jpa[2] = {ja[0], ja[1]};
  double* jpb[2] = {jb[0], jb[1]};
  a.Evaluate(params, ra, jpa);
  b.Evaluate(params, rb, jpb);
  for (int r = 0; r < R; ++r) *worst = std::max(*worst, std::abs(ra[r] - rb[r]));
  for (int k = 0; k < 2; ++k) {
    for (int e = 0; e < R * P; ++e) {
      *worst = std::max(*worst, std::abs(ja[k][e] - jb[k][e]));
      *scale = std::max(*scale, std::abs(jb[k][e]));
    }
  }
}

}  // namespace

double jacobian_discrepancy(const GraphView& g, const double* poses, double* max_abs) {
  check_graph(g);
  const int ps = pose_size(g);
  std::vector<double> x(poses, poses + ps * g.num_nodes);
  check_poses(g, x.data());
  double worst = 0.0, scale = 0.0;
  for (int64_t k = 0; k < g.num_edges; ++k) {
    const double* params[2] = {x.data() + ps * g.edge_i[k], x.data() + ps * g.edge_j[k]};
    if (g.planar) {
      const EdgeData2 d = edge_data2(g, k);
      ceres::AutoDiffCostFunction<Edge2Autodiff, 3, 3, 3> autodiff(new Edge2Autodiff(d));
      compare_edge<3, 3>(Edge2Analytic(d), autodiff, params, &worst, &scale);
    } else {
      const EdgeData d = edge_data(g, k);
      ceres::AutoDiffCostFunction<EdgeAutodiff, 6, 7, 7> autodiff(new EdgeAutodiff(d));
      compare_edge<6, 7>(EdgeAnalytic(d), autodiff, params, &worst, &scale);
    }
  }
  if (max_abs) *max_abs = scale;
  return worst;
}

}  // namespace posegraph
}  // namespace slc2
