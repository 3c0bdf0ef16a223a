//! The same camera frames in every form a user sends them (issue 20's input-form matrix), as
//! real files written and read back: each form must land within 5 deg / 15 cm of the ground
//! truth, and `success` must be true only when it does.

mod common;

use common::*;
use gpcr::cloud::PointCloud;
use gpcr::cloud::io::write_ply;
use gpcr::cloud::io::{ReadOptions, read_cloud};
use gpcr::eval::pose_errors;
use gpcr::register::Transform;
use gpcr::register::params::RegistrationParams;
use gpcr::register::pipeline::{Quiet, register};
use gpcr::register::refine::Residual;
use gpcr::register::refine_plan::RefineReason;
use gpcr::register::result::RegistrationResult;
use gpcr::register::sensing::SensorEvidence;
use nalgebra::{Rotation3, Vector3};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Frames 100 -> 150 of 7-Scenes redkitchen: 9.3 degrees, 0.40 m, overlap about 0.58.
const PAIR: (usize, usize) = (100, 150);

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("gpcr-forms-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// The frame's points as a depth camera tool exports them: camera coordinates, no intrinsics.
fn bare(i: usize) -> PointCloud {
    let c = frame_cloud(i);
    PointCloud { points: c.points, normals: None, colors: None, camera: None, viewpoint: None }
}

fn read(path: &Path) -> PointCloud {
    read_cloud(path, &ReadOptions::default()).unwrap_or_else(|e| panic!("{}: {e}", path.display())).0
}

fn write_pcd(path: &Path, c: &PointCloud) {
    let mut f = std::fs::File::create(path).unwrap();
    let n = c.points.len();
    write!(
        f,
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {n}\nHEIGHT 1\n\
         VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA binary\n"
    )
    .unwrap();
    let bytes: Vec<u8> = c.points.iter().flat_map(|p| p.iter().flat_map(|v| v.to_le_bytes())).collect();
    f.write_all(&bytes).unwrap();
}

fn write_xyz(path: &Path, c: &PointCloud) {
    let text: String = c.points.iter().map(|p| format!("{} {} {}\n", p[0], p[1], p[2])).collect();
    std::fs::write(path, text).unwrap();
}

/// A rigid pose from a rotation vector (radians) and a translation.
fn pose(axis_angle: [f64; 3], t: [f64; 3]) -> Transform {
    let r = Rotation3::from_scaled_axis(Vector3::from(axis_angle));
    let mut m = Transform::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(r.matrix());
    m[(0, 3)] = t[0];
    m[(1, 3)] = t[1];
    m[(2, 3)] = t[2];
    m
}

fn moved(c: &PointCloud, m: &Transform) -> PointCloud {
    let points = c
        .points
        .iter()
        .map(|p| {
            let v = m * nalgebra::Vector4::new(p[0] as f64, p[1] as f64, p[2] as f64, 1.0);
            [v.x as f32, v.y as f32, v.z as f32]
        })
        .collect();
    PointCloud { points, normals: None, colors: None, camera: None, viewpoint: None }
}

/// Register and check against `gt`: within 5 deg / 15 cm and called a success.
fn check(form: &str, source: &PointCloud, target: &PointCloud, gt: &Transform) -> RegistrationResult {
    let r = register(source, target, &RegistrationParams::default(), &Quiet).unwrap();
    let (re, te) = pose_errors(&as_matrix(&r.transform), gt);
    assert!(re < 5.0 && te < 0.15, "{form}: {re:.2} deg, {te:.3} m off; plan {:?}", r.refinement);
    assert!(r.success, "{form}: right pose not trusted: {:?}; plan {:?}", r.reason, r.refinement);
    r
}

#[test]
fn camera_frames_register_alike_in_every_form() {
    require_test_data!();
    let gt = frame_gt(PAIR.0, PAIR.1);
    let dir = scratch("all");
    // Depth PNG + intrinsics: the camera is given.
    let r = check("depth png", &frame_cloud(PAIR.0), &frame_cloud(PAIR.1), &gt);
    assert_eq!(r.refinement.source_sensor.evidence, SensorEvidence::Camera);
    let (s, t) = (bare(PAIR.0), bare(PAIR.1));
    let mut files: Vec<(&str, PathBuf, PathBuf)> = Vec::new();
    let path = |name: &str, role: &str| dir.join(format!("{name}-{role}"));
    // PLY in camera coordinates, no intrinsics: the points show the sensor at the origin.
    write_ply(&path("plain", "s.ply"), &s).unwrap();
    write_ply(&path("plain", "t.ply"), &t).unwrap();
    files.push(("ply", path("plain", "s.ply"), path("plain", "t.ply")));
    // With normals, as Open3D writes them (here: the reader's own estimate, facing the camera).
    let with_normals = |c: &PointCloud| {
        let mut c = frame_cloud_with_normals(c);
        c.camera = None;
        c
    };
    write_ply(&path("normals", "s.ply"), &with_normals(&s)).unwrap();
    write_ply(&path("normals", "t.ply"), &with_normals(&t)).unwrap();
    files.push(("ply with normals", path("normals", "s.ply"), path("normals", "t.ply")));
    // Per-point colour.
    let colored = |i: usize| {
        let opts = ReadOptions {
            intrinsics: Some(kinect()),
            color_image: Some(std::fs::read(frame_path(i, "color.jpg")).unwrap()),
            ..Default::default()
        };
        let mut c = read_cloud(&frame_path(i, "depth.png"), &opts).unwrap().0;
        c.camera = None;
        c
    };
    write_ply(&path("rgb", "s.ply"), &colored(PAIR.0)).unwrap();
    write_ply(&path("rgb", "t.ply"), &colored(PAIR.1)).unwrap();
    files.push(("ply with colour", path("rgb", "s.ply"), path("rgb", "t.ply")));
    write_pcd(&path("pcd", "s.pcd"), &s);
    write_pcd(&path("pcd", "t.pcd"), &t);
    files.push(("binary pcd", path("pcd", "s.pcd"), path("pcd", "t.pcd")));
    write_xyz(&path("xyz", "s.xyz"), &s);
    write_xyz(&path("xyz", "t.xyz"), &t);
    files.push(("xyz text", path("xyz", "s.xyz"), path("xyz", "t.xyz")));
    let thin =
        |c: &PointCloud| PointCloud { points: c.points.iter().step_by(4).copied().collect(), ..c.clone() };
    write_ply(&path("thin4", "s.ply"), &thin(&s)).unwrap();
    write_ply(&path("thin4", "t.ply"), &thin(&t)).unwrap();
    files.push(("every 4th point", path("thin4", "s.ply"), path("thin4", "t.ply")));
    for (form, sp, tp) in &files {
        let r = check(form, &read(sp), &read(tp), &gt);
        // Camera frames stay single views: GICP, and the free-space check that backs the verdict.
        assert_eq!(r.refinement.reason, RefineReason::SensorFrames, "{form}: {:?}", r.refinement);
        assert_eq!(r.refinement.residual, Some(Residual::Gicp), "{form}");
        assert_eq!(r.refinement.source_sensor.evidence, SensorEvidence::SensorFrame, "{form}");
        assert!(r.visibility.is_some(), "{form}: no free-space check");
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn frames_moved_into_a_world_frame_give_the_moved_answer() {
    require_test_data!();
    // Each frame moved by its own pose, as a SLAM system exports them: the answer must be
    // Q T P^-1, and nothing may assume the sensor at the origin.
    let (p, q) = (pose([0.9, -1.7, 0.4], [2.1, -2.6, 1.3]), pose([-2.2, 0.3, 1.1], [-1.4, 2.8, -0.7]));
    let gt = q * frame_gt(PAIR.0, PAIR.1) * p.try_inverse().unwrap();
    let dir = scratch("world");
    write_ply(&dir.join("s.ply"), &moved(&bare(PAIR.0), &p)).unwrap();
    write_ply(&dir.join("t.ply"), &moved(&bare(PAIR.1), &q)).unwrap();
    let r = register(
        &read(&dir.join("s.ply")),
        &read(&dir.join("t.ply")),
        &RegistrationParams::default(),
        &Quiet,
    )
    .unwrap();
    // Scored in the cameras' frames, as every other form (bench/unmove.py): a translation error
    // is taken at the source frame's origin, here 3.6 m from the points, where the same rotation
    // error reads 6 cm larger per degree.
    let est = as_matrix(&r.transform);
    let (re, te) = pose_errors(&(q.try_inverse().unwrap() * est * p), &frame_gt(PAIR.0, PAIR.1));
    assert!(re < 5.0 && te < 0.15, "world: {re:.2} deg, {te:.3} m off; plan {:?}", r.refinement);
    assert!(r.success, "world: right pose not trusted: {:?}", r.reason);
    let (_, te_world) = pose_errors(&est, &gt);
    assert!(
        te_world < 0.15 + 0.065 * re,
        "the moved answer is not Q T P^-1: {te_world:.3} m at the world origin"
    );
    // The sensors are found where the poses put them (the search lands within a few decimetres).
    for (sensed, m) in [(&r.refinement.source_sensor, p), (&r.refinement.target_sensor, q)] {
        assert_eq!(sensed.evidence, SensorEvidence::Recovered, "{sensed:?}");
        let o = sensed.origin.expect("a recovered sensor has a position");
        let d = ((o[0] - m[(0, 3)]).powi(2) + (o[1] - m[(1, 3)]).powi(2) + (o[2] - m[(2, 3)]).powi(2)).sqrt();
        assert!(d < 0.4, "sensor found {d:.2} m from where it stood: {sensed:?}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn frames_that_do_not_overlap_are_no_success_in_any_form() {
    require_test_data!();
    // Frames 0 and 400 look at different parts of the kitchen (4% overlap under ground truth).
    let p = pose([0.4, 1.2, -0.3], [1.0, 0.5, -2.0]);
    let forms = [("ply", bare(0), bare(400)), ("world", moved(&bare(0), &p), moved(&bare(400), &p))];
    for (form, s, t) in forms {
        let r = register(&s, &t, &RegistrationParams::default(), &Quiet).unwrap();
        assert!(!r.success, "{form}: a pose was trusted between views that do not overlap");
    }
}

#[test]
fn a_translation_the_overlap_cannot_pin_is_no_success() {
    require_test_data!();
    // Two pairs whose best pose slid along a line the overlapping surfaces leave free (floor and
    // one wall), called a success before the verdict measured it: frames 685 -> 785 as PLY
    // (0.6 deg, 31 cm off, 23 matches) and 650 -> 750 as every 4th point (94 deg, 12 matches).
    let thin = |c: PointCloud| PointCloud { points: c.points.iter().step_by(4).copied().collect(), ..c };
    let cases = [
        ("685-785 ply", bare(685), bare(785), (685, 785)),
        ("650-750 thin4", thin(bare(650)), thin(bare(750)), (650, 750)),
    ];
    for (form, s, t, (i, j)) in cases {
        let r = register(&s, &t, &RegistrationParams::default(), &Quiet).unwrap();
        let (re, te) = pose_errors(&as_matrix(&r.transform), &frame_gt(i, j));
        let right = re <= 15.0 && te <= 0.3;
        assert_eq!(
            r.success, right,
            "{form}: success {} at {re:.1} deg, {te:.2} m: {:?}",
            r.success, r.reason
        );
        let c = r.refinement.effect.and_then(|e| e.translation_constraint).expect("the overlap is measured");
        if !right && c.weakest < 0.02 {
            assert!(
                r.reason.as_deref().is_some_and(|why| why.contains("translation unconstrained")),
                "{form}: refused, but not for the loose translation ({c:?}): {:?}",
                r.reason
            );
        }
    }
}

/// The frame's cloud with normals estimated by the library's own rule, facing its camera.
fn frame_cloud_with_normals(c: &PointCloud) -> PointCloud {
    use gpcr::cloud::index::SpatialIndex;
    use gpcr::cloud::normals::estimate_normals;
    let index = SpatialIndex::new(&c.points);
    let normals = estimate_normals(&c.points, &index, 0.05, 30, [0.0; 3]);
    PointCloud { normals: Some(normals), ..c.clone() }
}

/// A cloud as a PCD that states where its sensor stood (`VIEWPOINT`, the pose's translation
/// and rotation as PCL writes them).
fn pcd_with_viewpoint(c: &PointCloud, m: &Transform) -> Vec<u8> {
    let q = nalgebra::UnitQuaternion::from_matrix(&m.fixed_view::<3, 3>(0, 0).into_owned());
    let mut f = format!(
        "# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH {n}\nHEIGHT 1\n\
         VIEWPOINT {} {} {} {} {} {} {}\nPOINTS {n}\nDATA ascii\n",
        m[(0, 3)],
        m[(1, 3)],
        m[(2, 3)],
        q.w,
        q.i,
        q.j,
        q.k,
        n = c.points.len()
    );
    for p in &c.points {
        f.push_str(&format!("{} {} {}\n", p[0], p[1], p[2]));
    }
    f.into_bytes()
}

#[test]
fn a_pcd_viewpoint_is_the_sensor_it_states() {
    // gpcr sample's synthetic pair (no data needed), each view moved into a world frame and
    // written as PCD with its sensor pose in VIEWPOINT: the free-space checks look from there.
    // (Seed 11 shows issue 20's form spread: the PNGs' 36 inliers waive a weak translation
    // constraint, these 26 do not.)
    use gpcr::synth::{View, sample_pair};
    let pair = sample_pair(3, false);
    let k = pair.intrinsics;
    let depth_scale = pair.info()["depth_scale"].as_f64().unwrap();
    let depth_frame = |view| {
        let opts = ReadOptions { intrinsics: Some(k), depth_scale, ..Default::default() };
        gpcr::cloud::io::parse_cloud("v.png", &pair.depth_png(view), &opts).unwrap().0
    };
    let camera_frame = |view| PointCloud { camera: None, ..depth_frame(view) };
    let (p, q) = (pose([0.3, -0.8, 0.2], [2.0, -1.0, 0.5]), pose([-0.5, 0.4, 0.9], [-1.5, 3.0, 1.2]));
    let dir = scratch("viewpoint");
    let (sp, tp) = (dir.join("source.pcd"), dir.join("target.pcd"));
    std::fs::write(&sp, pcd_with_viewpoint(&moved(&camera_frame(View::Source), &p), &p)).unwrap();
    std::fs::write(&tp, pcd_with_viewpoint(&moved(&camera_frame(View::Target), &q), &q)).unwrap();
    let (s, t) = (read(&sp), read(&tp));
    assert_eq!(s.viewpoint, Some([2.0, -1.0, 0.5]));
    let r = register(&s, &t, &RegistrationParams::default(), &Quiet).unwrap();
    for (sensed, m) in [(&r.refinement.source_sensor, p), (&r.refinement.target_sensor, q)] {
        assert_eq!(sensed.evidence, SensorEvidence::Stated, "{sensed:?}");
        let o = sensed.origin.expect("a stated sensor has a position");
        assert!((0..3).all(|i| (o[i] - m[(i, 3)]).abs() < 1e-5), "{o:?}");
        assert!(sensed.hidden.is_some_and(|h| h < 0.04), "seen from its sensor, nothing hides: {sensed:?}");
    }
    // The answer in the moved frames: Q T P^-1.
    let gt = q * pair.transform * p.try_inverse().unwrap();
    let (re, te) = pose_errors(&as_matrix(&r.transform), &gt);
    assert!(re < 5.0 && te < 0.15, "{re:.2} deg {te:.3} m");
    assert!(r.visibility.is_some(), "the free-space check ran from the stated sensors");
    // The same verdict as the depth PNGs with their intrinsics.
    let png = register(
        &depth_frame(View::Source),
        &depth_frame(View::Target),
        &RegistrationParams::default(),
        &Quiet,
    )
    .unwrap();
    assert!(png.success, "{:?}", png.reason);
    assert_eq!(
        r.success, png.success,
        "PCD with VIEWPOINT: {:?} {} inliers {:?}; depth PNG: {:?} {} inliers {:?}",
        r.reason, r.inliers, r.refinement.effect, png.reason, png.inliers, png.refinement.effect
    );
    std::fs::remove_dir_all(&dir).ok();
}
