//! `lodestar pose`, run as a process: docs/design.md's contract and its errors.

use std::io::Write;
use std::path::PathBuf;

use lodestar_synthetic::{generate_scene, rng_for, Scene, SceneSpec};
use lodestar_tests::lodestar;
use nalgebra::Matrix3;
use serde_json::Value;

fn temp_csv(name: &str, text: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("lodestar-pose-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join(name);
    std::fs::File::create(&path)
        .unwrap()
        .write_all(text.as_bytes())
        .unwrap();
    path
}

fn scene_csv(scene: &Scene) -> String {
    let mut s = String::from("u,v,x,y,z\n");
    for (c, r) in scene.pixels.iter().zip(&scene.points) {
        s.push_str(&format!("{},{},{},{},{}\n", c.x, c.y, r.x, r.y, r.z));
    }
    s
}

const CAMERA: &str = "554,554,320,240";

#[test]
fn pose_prints_the_contract_json_and_the_right_pose() {
    let scene = generate_scene(&SceneSpec::default(), &mut rng_for("pose_cli"));
    let path = temp_csv("scene.csv", &scene_csv(&scene));
    for solver in ["fast", "paper"] {
        let out = lodestar(&[
            "pose",
            "--camera",
            CAMERA,
            "--input",
            path.to_str().unwrap(),
            "--solver",
            solver,
        ]);
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let stdout = String::from_utf8(out.stdout).unwrap();
        assert_eq!(
            stdout.trim().lines().count(),
            1,
            "one JSON object on one line"
        );
        let v: Value = serde_json::from_str(stdout.trim()).unwrap();
        let r = v["R"].as_array().expect("R");
        let mut a = Matrix3::zeros();
        for (i, row) in r.iter().enumerate() {
            for (j, x) in row.as_array().expect("row").iter().enumerate() {
                a[(i, j)] = x.as_f64().unwrap();
            }
        }
        let b: Vec<f64> = v["b"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect();
        let inliers = v["inliers"].as_array().unwrap();
        // The contract: at least one RANSAC iteration ran, and it took time.
        assert!(v["iterations"].as_u64().unwrap() >= 1);
        assert!(v["time_us"].as_f64().unwrap() > 0.0);
        // R is the paper's A: orthogonal (to f64 rounding, which the JSON
        // keeps: 1e-9 is far above it) and close to the truth.
        assert!((a * a.transpose() - Matrix3::identity()).norm() < 1e-9);
        let angle =
            lodestar_geometry::pose::rotation_angle(&(a * scene.truth.rotation.transpose()));
        // 0.5 deg of roll or pitch shifts the image by 554 px x 8.7 mrad =
        // 4.8 px, past the 3 px inlier threshold: such a fix has lost its inliers.
        assert!(
            angle.to_degrees() < 0.5,
            "rotation off by {} deg",
            angle.to_degrees()
        );
        // 10 m is twice the largest 99.9% Cramér-Rao semi-axis of scenes of
        // this spec (5.0 m over ransac_accuracy's 60 frames at 50% outliers).
        let err = nalgebra::Vector3::new(b[0], b[1], b[2]) - scene.truth.centre;
        assert!(
            err.norm() < 10.0,
            "{solver}: centre off by {} m",
            err.norm()
        );
        // Exactly 250 of the 500 matches are right (the spec's 50%); a 3 px
        // threshold keeps 98.9% of 1 px-noise inliers (χ²₂ at 9), about 247,
        // so 240 allows 4% missed; every inlier must be a right match (checked
        // below), so there are at most 250 and the upper bound is slack.
        assert!(
            inliers.len() >= 240 && inliers.len() <= 260,
            "{} inliers",
            inliers.len()
        );
        for i in inliers {
            assert!(scene.is_inlier[i.as_u64().unwrap() as usize]);
        }
    }
}

fn stderr_of(args: &[&str]) -> String {
    let out = lodestar(args);
    assert!(!out.status.success(), "expected failure for {args:?}");
    assert_eq!(out.status.code(), Some(1));
    String::from_utf8(out.stderr).unwrap()
}

#[test]
fn pose_errors_name_the_problem() {
    let missing = std::env::temp_dir().join("lodestar-no-such-file.csv");
    let e = stderr_of(&[
        "pose",
        "--camera",
        CAMERA,
        "--input",
        missing.to_str().unwrap(),
    ]);
    assert!(
        e.contains("cannot read") && e.contains("lodestar-no-such-file.csv"),
        "{e}"
    );

    let bad_header = temp_csv("header.csv", "u,v,x,y\n1,2,3,4\n");
    let e = stderr_of(&[
        "pose",
        "--camera",
        CAMERA,
        "--input",
        bad_header.to_str().unwrap(),
    ]);
    assert!(e.contains("header.csv") && e.contains("header"), "{e}");

    let nan = temp_csv("nan.csv", "u,v,x,y,z\n1,2,3,4,5\n1,2,NaN,4,5\n1,2,3,4,5\n");
    let e = stderr_of(&["pose", "--camera", CAMERA, "--input", nan.to_str().unwrap()]);
    assert!(e.contains("line 3") && e.contains("'x'"), "{e}");

    let two = temp_csv("two.csv", "u,v,x,y,z\n1,2,3,4,5\n6,7,8,9,10\n");
    let e = stderr_of(&["pose", "--camera", CAMERA, "--input", two.to_str().unwrap()]);
    assert!(e.contains("too few correspondences: 2 given"), "{e}");

    let e = stderr_of(&[
        "pose",
        "--camera",
        "554,554,320",
        "--input",
        two.to_str().unwrap(),
    ]);
    assert!(e.contains("--camera"), "{e}");

    let e = stderr_of(&[
        "pose",
        "--camera",
        CAMERA,
        "--input",
        two.to_str().unwrap(),
        "--confidence",
        "1.5",
    ]);
    assert!(e.contains("confidence"), "{e}");
}
