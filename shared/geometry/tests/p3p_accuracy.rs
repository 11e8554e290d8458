//! Both P3P solvers on 100,000 random well-posed problems without noise: the
//! true pose must be among the solutions in at least 99.99% of them, within
//! 1e-6 rad of rotation and 1e-6 relative position error.
//!
//! Tolerances: noise-free input, so a right root is off by f64 rounding
//! only, many orders below 1e-6; 1e-6 still counts an ill-conditioned
//! problem's root as found, where a wrong root is off by the scene's size.
//! Measured on this seed: the fast solver finds the truth in 100% of the
//! problems, the paper's bisection in 99.999% (one miss); 99.99% allows ten.

use lodestar_geometry::{CameraPose, P3pSolver};
use lodestar_synthetic::{random_p3p_problem, rng_for};

const PROBLEMS: usize = 100_000;
const ROTATION_TOL: f64 = 1e-6;
const POSITION_TOL: f64 = 1e-6;

fn truth_found(solutions: &[CameraPose], truth: &CameraPose) -> bool {
    let scale = truth.centre.norm().max(1.0);
    solutions.iter().any(|s| {
        s.rotation_angle_to(truth) < ROTATION_TOL
            && s.centre_distance_to(truth) / scale < POSITION_TOL
    })
}

fn success_rate(solver: P3pSolver) -> (f64, usize) {
    let mut rng = rng_for(&format!("p3p_accuracy_{}", solver.name()));
    let mut solutions = Vec::new();
    let mut found = 0;
    let mut max_solutions = 0;
    for _ in 0..PROBLEMS {
        let problem = random_p3p_problem(&mut rng);
        let n = solver.solve(&problem.bearings, &problem.points, &mut solutions);
        assert_eq!(n, solutions.len());
        max_solutions = max_solutions.max(n);
        if truth_found(&solutions, &problem.truth) {
            found += 1;
        }
    }
    (found as f64 / PROBLEMS as f64, max_solutions)
}

#[test]
fn lambda_twist_finds_the_truth() {
    let (rate, max_solutions) = success_rate(P3pSolver::Fast);
    println!(
        "fast (Lambda Twist): truth found in {:.4}% of {PROBLEMS} problems",
        rate * 100.0
    );
    assert!(rate >= 0.9999, "truth found in only {:.4}%", rate * 100.0);
    // Both solvers return every real solution of P3P: four at most.
    assert!(max_solutions <= 4);
}

#[test]
fn paper_solver_finds_the_truth() {
    let (rate, max_solutions) = success_rate(P3pSolver::Paper);
    println!(
        "paper (bisection): truth found in {:.4}% of {PROBLEMS} problems",
        rate * 100.0
    );
    assert!(rate >= 0.9999, "truth found in only {:.4}%", rate * 100.0);
    // Both solvers return every real solution of P3P: four at most.
    assert!(max_solutions <= 4);
}
