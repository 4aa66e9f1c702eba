// pybind11 bindings of the pose-graph core: numpy in, numpy + summary dict out. The Python wrapper
// (slc2.ops.posegraph) validates graphs with friendly errors; the checks here guard the kernel itself.
#include "bindings/common.h"

#ifdef SLC2_WITH_CERES
#include "posegraph/posegraph.h"
#endif

namespace slc2 {

#ifdef SLC2_WITH_CERES
namespace {

struct GraphArrays {
  carray<int64_t> edge_i, edge_j;
  carray<double> measurements, information;
  carray<int8_t> kinds;

  // `poses` [N, 7] (SE(3)) or [N, 3] (planar SE(2)) decides the kind of graph.
  posegraph::GraphView view(const carray<double>& poses) const {
    if (poses.ndim() != 2 || (poses.shape(1) != 7 && poses.shape(1) != 3))
      throw std::invalid_argument("poses: expected shape [N, 7] (SE(3)) or [N, 3] (SE(2))");
    const py::ssize_t num_nodes = poses.shape(0);
    const bool planar = poses.shape(1) == 3;
    const py::ssize_t d = planar ? 3 : 6;
    const py::ssize_t m = edge_i.shape(0);
    check_shape(edge_i, "edge_i", {-1});
    check_shape(edge_j, "edge_j", {m});
    check_shape(measurements, "measurements", {m, poses.shape(1)});
    check_shape(information, "information", {m, d, d});
    check_shape(kinds, "kinds", {m});
    posegraph::GraphView g;
    g.planar = planar;
    g.num_nodes = num_nodes;
    g.num_edges = m;
    g.edge_i = edge_i.data();
    g.edge_j = edge_j.data();
    g.measurements = measurements.data();
    g.information = information.data();
    g.kinds = kinds.data();
    return g;
  }
};

posegraph::SolveOptions make_options(int max_iterations, int num_threads, const std::string& robust,
                                     double robust_scale, const std::string& jacobian,
                                     const std::string& sparse_library, double function_tolerance,
                                     double gradient_tolerance, double parameter_tolerance,
                                     const std::string& strategy, double initial_trust_region_radius,
                                     bool use_postordering, bool extrapolated_stop, bool verbose,
                                     const std::string& initialization) {
  posegraph::SolveOptions o;
  o.max_iterations = max_iterations;
  o.num_threads = num_threads;
  o.robust = robust;
  o.robust_scale = robust_scale;
  o.jacobian = jacobian;
  o.sparse_library = sparse_library;
  o.function_tolerance = function_tolerance;
  o.gradient_tolerance = gradient_tolerance;
  o.parameter_tolerance = parameter_tolerance;
  o.strategy = strategy;
  o.initial_trust_region_radius = initial_trust_region_radius;
  o.use_postordering = use_postordering;
  o.extrapolated_stop = extrapolated_stop;
  o.verbose = verbose;
  o.initialization = initialization;
  return o;
}

}  // namespace
#endif

void bind_posegraph(py::module_& m) {
#ifdef SLC2_WITH_CERES
  m.def(
      "posegraph_solve",
      [](const carray<double>& poses, const carray<int64_t>& edge_i, const carray<int64_t>& edge_j,
         const carray<double>& measurements, const carray<double>& information, const carray<int8_t>& kinds,
         const carray<int64_t>& fixed, int max_iterations, int num_threads, const std::string& robust,
         double robust_scale, const std::string& jacobian, const std::string& sparse_library,
         double function_tolerance, double gradient_tolerance, double parameter_tolerance,
         const std::string& strategy, double initial_trust_region_radius, bool use_postordering,
         bool extrapolated_stop, bool verbose, const std::string& initialization) {
        check_shape(fixed, "fixed", {-1});
        GraphArrays ga{edge_i, edge_j, measurements, information, kinds};
        const posegraph::GraphView g = ga.view(poses);
        const auto opt = make_options(max_iterations, num_threads, robust, robust_scale, jacobian, sparse_library,
                                      function_tolerance, gradient_tolerance, parameter_tolerance, strategy,
                                      initial_trust_region_radius, use_postordering, extrapolated_stop,
                                      verbose, initialization);
        carray<double> out({poses.shape(0), poses.shape(1)});
        std::copy(poses.data(), poses.data() + poses.size(), out.mutable_data());
        posegraph::SolveSummary s;
        {
          py::gil_scoped_release nogil;
          s = posegraph::solve(g, out.mutable_data(), fixed.data(), fixed.shape(0), opt);
        }
        py::dict d;
        d["initial_cost"] = s.initial_cost;
        d["final_cost"] = s.final_cost;
        d["iterations"] = s.iterations;
        d["successful_steps"] = s.successful_steps;
        d["seconds"] = s.seconds;
        d["linear_solver_seconds"] = s.linear_solver_seconds;
        d["jacobian_seconds"] = s.jacobian_seconds;
        d["preprocessor_seconds"] = s.preprocessor_seconds;
        d["initialization_seconds"] = s.initialization_seconds;
        d["termination"] = s.termination;
        d["message"] = s.message;
        d["usable"] = s.usable;
        d["sparse_library"] = s.sparse_library;
        return py::make_tuple(out, d);
      },
      py::arg("poses"), py::arg("edge_i"), py::arg("edge_j"), py::arg("measurements"), py::arg("information"),
      py::arg("kinds"), py::arg("fixed"), py::arg("max_iterations") = 100, py::arg("num_threads") = 1,
      py::arg("robust") = "none", py::arg("robust_scale") = 1.0, py::arg("jacobian") = "analytic",
      py::arg("sparse_library") = "auto", py::arg("function_tolerance") = 1e-6,
      py::arg("gradient_tolerance") = 1e-10, py::arg("parameter_tolerance") = 1e-8,
      py::arg("strategy") = "levenberg_marquardt", py::arg("initial_trust_region_radius") = 1e4,
      py::arg("use_postordering") = true, py::arg("extrapolated_stop") = true, py::arg("verbose") = false,
      py::arg("initialization") = "none",
      "Trust-region solve of an SE(3) or SE(2) pose graph with Ceres (sparse normal Cholesky).\n\n"
      "poses [N,7] (t, quat xyzw) or [N,3] (x, y, theta), edge_i/edge_j [M] int64, measurements [M,7] / [M,3],\n"
      "information [M,6,6] / [M,3,3],\n"
      "kinds [M] int8 (0 odometry, 1 loop; the robust loss applies to loops), fixed [F] int64.\n"
      "Returns (optimised poses [N,7], summary dict). Cost = 0.5 * sum rho(|U e|^2), Omega = U^T U.");

  m.def(
      "posegraph_chordal_init",
      [](const carray<double>& poses, const carray<int64_t>& edge_i, const carray<int64_t>& edge_j,
         const carray<double>& measurements, const carray<double>& information, const carray<int8_t>& kinds,
         const carray<int64_t>& fixed) {
        check_shape(fixed, "fixed", {-1});
        GraphArrays ga{edge_i, edge_j, measurements, information, kinds};
        const posegraph::GraphView g = ga.view(poses);
        carray<double> out({poses.shape(0), poses.shape(1)});
        std::copy(poses.data(), poses.data() + poses.size(), out.mutable_data());
        {
          py::gil_scoped_release nogil;
          posegraph::chordal_initialize(g, out.mutable_data(), fixed.data(), fixed.shape(0));
        }
        return out;
      },
      py::arg("poses"), py::arg("edge_i"), py::arg("edge_j"), py::arg("measurements"), py::arg("information"),
      py::arg("kinds"), py::arg("fixed"),
      "Chordal initialisation (rotations, then translations, by sparse linear least squares) of the free\n"
      "nodes; the fixed ones keep their poses. Arrays as posegraph_solve; returns poses [N,7] / [N,3].");

  m.def(
      "posegraph_evaluate",
      [](const carray<double>& poses, const carray<int64_t>& edge_i, const carray<int64_t>& edge_j,
         const carray<double>& measurements, const carray<double>& information, const carray<int8_t>& kinds,
         const std::string& robust, double robust_scale) {
        GraphArrays ga{edge_i, edge_j, measurements, information, kinds};
        const posegraph::GraphView g = ga.view(poses);
        posegraph::SolveOptions opt;
        opt.robust = robust;
        opt.robust_scale = robust_scale;
        carray<double> res({edge_i.shape(0), py::ssize_t(posegraph::residual_size(g))});
        double cost;
        {
          py::gil_scoped_release nogil;
          cost = posegraph::evaluate(g, poses.data(), opt, res.mutable_data());
        }
        return py::make_tuple(cost, res);
      },
      py::arg("poses"), py::arg("edge_i"), py::arg("edge_j"), py::arg("measurements"), py::arg("information"),
      py::arg("kinds"), py::arg("robust") = "none", py::arg("robust_scale") = 1.0,
      "Cost and whitened residuals [M,6] / [M,3] (after Ceres' robust-loss correction when robust != 'none').");

  m.def(
      "posegraph_jacobian_check",
      [](const carray<double>& poses, const carray<int64_t>& edge_i, const carray<int64_t>& edge_j,
         const carray<double>& measurements, const carray<double>& information, const carray<int8_t>& kinds) {
        GraphArrays ga{edge_i, edge_j, measurements, information, kinds};
        const posegraph::GraphView g = ga.view(poses);
        double scale = 0.0;
        const double worst = posegraph::jacobian_discrepancy(g, poses.data(), &scale);
        return py::make_tuple(worst, scale);
      },
      py::arg("poses"), py::arg("edge_i"), py::arg("edge_j"), py::arg("measurements"), py::arg("information"),
      py::arg("kinds"),
      "(max |analytic - autodiff| over residuals and ambient Jacobians, max |autodiff Jacobian|).");
#else
  (void)m;
#endif
}

}  // namespace slc2
