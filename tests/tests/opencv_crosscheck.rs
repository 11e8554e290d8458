//! lodestar against OpenCV 4.6 (`solveP3P`, `solvePnPRansac`) on identical data.

use lodestar_bench::opencv_peer::{self, OpenCvProblem, OpenCvRansac};
use lodestar_geometry::{estimate_pose, CameraPose, P3pSolver, PinholeCamera, PoseOptions};
use lodestar_synthetic::{generate_scene, random_p3p_problem, rng_for, SceneSpec};
use nalgebra::Vector2;

fn same_pose(a: &CameraPose, b: &CameraPose, metres: f64, radians: f64) -> bool {
    a.centre_distance_to(b) < metres && a.rotation_angle_to(b) < radians
}

/// On 10,000 random well-posed problems without noise (the same generator
/// as the solver accuracy tests, pixels through a 554 px camera): every pose
/// OpenCV's Gao solver returns is also returned by both lodestar solvers, and
/// lodestar returns at least as many real solutions. Gao's solver is less
/// accurate than ours (its poses are compared at 1e-4 relative), and misses a
/// solution now and then, so a match rate of 99.5% is required, not 100%.
#[test]
fn p3p_solutions_agree_with_opencv() {
    let camera = PinholeCamera::new(554.0, 554.0, 0.0, 0.0);
    let mut rng = rng_for("opencv_p3p_crosscheck");
    let problems = 10_000;
    let (mut cv_total, mut cv_matched, mut ours_more_or_equal) = (0, [0, 0], 0);
    let mut buf = Vec::new();
    for _ in 0..problems {
        let p = random_p3p_problem(&mut rng);
        let px: Vec<Vector2<f64>> = p
            .bearings
            .iter()
            .map(|b| camera.project_camera_point(b).unwrap())
            .collect();
        let cv = OpenCvProblem::new(&camera, &px, &p.points).unwrap();
        let theirs = opencv_peer::solve_p3p(&cv).unwrap();
        cv_total += theirs.len();
        let scale = p.truth.centre.norm().max(1.0);
        for (k, solver) in [P3pSolver::Fast, P3pSolver::Paper].into_iter().enumerate() {
            solver.solve(&p.bearings, &p.points, &mut buf);
            cv_matched[k] += theirs
                .iter()
                .filter(|t| buf.iter().any(|s| same_pose(s, t, 1e-4 * scale, 1e-4)))
                .count();
            if k == 0 && buf.len() >= theirs.len() {
                ours_more_or_equal += 1;
            }
        }
    }
    println!(
        "{problems} problems: OpenCV returned {cv_total} solutions; matched by fast {}, by paper {}; \
         lodestar returned at least as many in {ours_more_or_equal}",
        cv_matched[0], cv_matched[1]
    );
    // Measured: 16,041 of OpenCV's 16,046 solutions matched by each solver
    // (99.97%), and at least as many solutions in all 10,000 problems.
    for matched in cv_matched {
        assert!(matched as f64 >= 0.995 * cv_total as f64);
    }
    assert!(ours_more_or_equal as f64 >= 0.995 * problems as f64);
}

/// At 50% outliers, lodestar's RANSAC is at least as accurate as OpenCV's
/// and agrees with it on the inlier set.
#[test]
fn ransac_agrees_with_opencv() {
    opencv::core::set_num_threads(1).unwrap();
    let spec = SceneSpec::default();
    let mut rng = rng_for("opencv_ransac_crosscheck");
    let (mut ours, mut p3p, mut magsac) = (Vec::new(), Vec::new(), Vec::new());
    let mut recall = [0.0; 2];
    for frame in 0..20 {
        let s = generate_scene(&spec, &mut rng);
        let mut options = PoseOptions::default();
        options.ransac.confidence = 0.99;
        options.ransac.seed = frame;
        let fix = estimate_pose(&s.camera, &s.pixels, &s.points, &options, None).unwrap();
        let cv = OpenCvProblem::new(&s.camera, &s.pixels, &s.points).unwrap();
        let a = opencv_peer::solve_pnp_ransac(&cv, OpenCvRansac::P3p, 3.0, 0.99, 10_000).unwrap();
        let b =
            opencv_peer::solve_pnp_ransac(&cv, OpenCvRansac::Magsac, 3.0, 0.99, 10_000).unwrap();
        ours.push(fix.pose.centre_distance_to(&s.truth));
        p3p.push(
            a.pose
                .map_or(f64::INFINITY, |p| p.centre_distance_to(&s.truth)),
        );
        magsac.push(
            b.pose
                .map_or(f64::INFINITY, |p| p.centre_distance_to(&s.truth)),
        );
        // Nearly every inlier OpenCV reports is one of ours, and ours are correct
        // matches. OpenCV's less accurate pose admits a few true matches ours
        // puts past 3 px: measured 98.2% shared at worst (frame 8, 4 of its
        // inliers not ours), so 98% has almost no margin on this seed.
        let mine: std::collections::HashSet<usize> = fix.inliers.iter().copied().collect();
        let shared = a.inliers.iter().filter(|i| mine.contains(i)).count();
        assert!(
            shared as f64 >= 0.98 * a.inliers.len() as f64,
            "frame {frame}: {shared} of OpenCV's {} inliers",
            a.inliers.len()
        );
        // A wrong match lands within 3 px of its projection by chance with
        // probability 250 * 28 px² / 307,200 px² = 2.3% per frame: allow 2
        // (measured: one frame of 20 with one).
        let wrong = fix.inliers.iter().filter(|&&i| !s.is_inlier[i]).count();
        assert!(
            wrong <= 2,
            "frame {frame}: {wrong} wrong matches among the inliers"
        );
        let true_inliers = s.is_inlier.iter().filter(|&&b| b).count() as f64;
        recall[0] += fix.inliers.len() as f64 / true_inliers / 20.0;
        recall[1] +=
            a.inliers.iter().filter(|&&i| s.is_inlier[i]).count() as f64 / true_inliers / 20.0;
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    println!(
        "true inliers found: lodestar {:.1}%, OpenCV P3P {:.1}%",
        recall[0] * 100.0,
        recall[1] * 100.0
    );
    println!(
        "mean centre error: lodestar {:.3} m, OpenCV P3P {:.3} m, OpenCV MAGSAC {:.3} m",
        mean(&ours),
        mean(&p3p),
        mean(&magsac)
    );
    // Measured 1.08 m against 4.79 m (P3P) and 11.87 m (MAGSAC); 5% lets a
    // tie through, so "at least as accurate" is what is asserted.
    assert!(
        mean(&ours) <= mean(&p3p) * 1.05,
        "lodestar less accurate than OpenCV P3P RANSAC"
    );
    assert!(
        mean(&ours) <= mean(&magsac) * 1.05,
        "lodestar less accurate than OpenCV MAGSAC"
    );
}
