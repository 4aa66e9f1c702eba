// SE(3) pose-graph optimisation on Ceres (compiled only where Ceres is found: SLC2_WITH_CERES).
//
// Poses are stored [N, 7] row-major: translation (x, y, z) then unit quaternion (x, y, z, w), the
// layout of g2o's VERTEX_SE3:QUAT and of Eigen::Quaterniond in memory. An edge i -> j carries the
// measured relative pose Z_ij (same 7-layout) and a 6x6 information matrix Omega (translation first).
//
// Residual (the quaternion form of Log(Z_ij^-1 T_i^-1 T_j); equal to it to first order):
//   T_err = Z^-1 T_i^-1 T_j,  e = [ t(T_err) ; 2 vec(q(T_err)) ]  (6), q(T_err) taken with w >= 0
//   (= [ t ; 2 sin(theta/2) axis ], theta in [0, pi], so stored quaternion signs do not matter)
// whitened as r = U e with U = L^T, Omega = L L^T, so that |r|^2 = e^T Omega e exactly, also for
// non-diagonal Omega (the Ceres pose_graph_3d example uses L e, which is e^T L^T L e != e^T Omega e).
// Cost = 0.5 * sum_edges rho(|r|^2), rho the identity except on loop edges when a robust loss is set.
//
// Planar graphs (GraphView::planar, g2o's VERTEX_SE2 / EDGE_SE2): poses [N, 3] (x, y, theta), measurements
// [M, 3], information [M, 3, 3]; g2o's SE(2) error
//   e = [ R(theta_z)^T (R(theta_i)^T (p_j - p_i) - p_z) ; wrap(theta_j - theta_i - theta_z) ],  wrap to [-pi, pi)
// whitened the same way. Solved natively in 3 parameters per pose (not embedded in SE(3), whose rotation
// error 2 sin(theta/2) would move the optimum).
#pragma once

#include <cstdint>
#include <string>

namespace slc2 {
namespace posegraph {

struct SolveOptions {
  int max_iterations = 100;
  int num_threads = 1;
  std::string robust = "none";    // "none" | "huber" | "cauchy" (applied to loop edges only)
  double robust_scale = 1.0;      // the loss's scale a, in whitened residual units
  std::string jacobian = "analytic";  // "analytic" | "autodiff"
  std::string sparse_library = "auto";  // "auto" (SuiteSparse, else Eigen) | "suitesparse" | "eigen"
  double function_tolerance = 1e-6;  // Ceres' defaults
  double gradient_tolerance = 1e-10;
  double parameter_tolerance = 1e-8;
  std::string strategy = "levenberg_marquardt";  // | "dogleg" (Ceres' trust-region strategies)
  double initial_trust_region_radius = 1e4;      // Ceres' default; larger starts nearer Gauss-Newton
  bool use_postordering = true;                  // Ceres' use_postordering (sparse Cholesky)
  // Ceres' function_tolerance tests a candidate step, so the last linear solve of every run is thrown away.
  // With this set, the run also stops after an accepted step d_k when the next decrease extrapolated from
  // the last two, d_k^2 / d_{k-1}, is below function_tolerance * cost: it is a bound where convergence is
  // superlinear (Gauss-Newton near the minimum) and d_k itself where it is linear (ratio ~ 1), so it never
  // stops earlier than the tolerance asks; it saves that confirming solve.
  bool extrapolated_stop = true;
  bool verbose = false;  // Ceres' per-iteration log and glog messages on stderr (silent otherwise)
  // "chordal": replace the free nodes' poses by chordal_initialize() before the trust-region solve;
  // "none": start from the given poses.
  std::string initialization = "none";
};

struct SolveSummary {
  double initial_cost = 0.0;
  double final_cost = 0.0;
  int iterations = 0;          // trust-region iterations (accepted + rejected steps; one linear solve each)
  int successful_steps = 0;
  double seconds = 0.0;        // Ceres' total time (problem set-up excluded)
  double linear_solver_seconds = 0.0;  // of which: sparse Cholesky (incl. forming J^T J)
  double jacobian_seconds = 0.0;       // of which: residual + Jacobian evaluation
  double preprocessor_seconds = 0.0;   // of which: ordering, symbolic analysis
  double initialization_seconds = 0.0; // chordal initialisation (before, and not part of, Ceres' total)
  std::string termination;     // CONVERGENCE | NO_CONVERGENCE | FAILURE | ...
  std::string message;
  bool usable = false;         // Ceres' IsSolutionUsable()
  std::string sparse_library;  // the sparse Cholesky library actually used
};

// The arrays of one graph; pointers are borrowed for the duration of a call.
struct GraphView {
  int64_t num_nodes = 0;
  int64_t num_edges = 0;
  const int64_t* edge_i = nullptr;      // [M]
  const int64_t* edge_j = nullptr;      // [M]
  const double* measurements = nullptr; // [M, 7]
  const double* information = nullptr;  // [M, 6, 6], symmetric positive definite
  const int8_t* kinds = nullptr;        // [M], 0 odometry, 1 loop
  bool planar = false;                  // SE(2): poses/measurements [*, 3], information [M, 3, 3]
};

// Values per pose / residual entries per edge of the graph's kind.
inline int pose_size(const GraphView& g) { return g.planar ? 3 : 7; }
inline int residual_size(const GraphView& g) { return g.planar ? 3 : 6; }

// Optimises `poses` ([N, 7], or [N, 3] planar; in place) with the nodes in `fixed` held constant.
// Throws std::invalid_argument on bad indices / non-SPD information / unknown options.
SolveSummary solve(const GraphView& g, double* poses, const int64_t* fixed, int64_t num_fixed,
                   const SolveOptions& opt);

// Chordal initialisation (posegraph_init.cpp): the free nodes' poses ([N, 7] / [N, 3], in place) from two
// sparse linear least-squares solves, rotations then translations; the fixed nodes' poses are read, kept.
// The graph must be connected to the fixed nodes (the Python wrapper checks it).
void chordal_initialize(const GraphView& g, double* poses, const int64_t* fixed, int64_t num_fixed);

// Cost (0.5 * sum rho(|r|^2)) at `poses` and the whitened residuals r ([M, 6] / [M, 3], may be null).
double evaluate(const GraphView& g, const double* poses, const SolveOptions& opt, double* residuals);

// Largest |analytic - autodiff| entry over all edges' ambient Jacobians ([6, 7] / [3, 3]) at `poses` (a self-check of
// the hand-written derivatives); `max_abs` receives the largest |autodiff| entry for scale.
double jacobian_discrepancy(const GraphView& g, const double* poses, double* max_abs);

}  // namespace posegraph
}  // namespace slc2
