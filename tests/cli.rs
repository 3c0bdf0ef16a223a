//! The `gpcr` binary as a user runs it: real files in, JSON and exit codes out.

mod common;

use common::*;
use gpcr::cloud::io::encode_ply;
use gpcr::eval::pose_errors;
use std::path::{Path, PathBuf};
use std::process::Command;

fn gpcr() -> Command {
    Command::new(env!("CARGO_BIN_EXE_gpcr"))
}

/// Synthetic pair `seed`'s depth PNGs written into `dir`, and its intrinsics as `--intrinsics`
/// takes them.
fn sample_pngs(dir: &Path, seed: u64) -> (PathBuf, PathBuf, String) {
    let pair = gpcr::synth::sample_pair(seed, false);
    let (s, t) = (dir.join("s.png"), dir.join("t.png"));
    std::fs::write(&s, pair.depth_png(gpcr::synth::View::Source)).unwrap();
    std::fs::write(&t, pair.depth_png(gpcr::synth::View::Target)).unwrap();
    let k = pair.info()["intrinsics"].as_array().unwrap().iter().map(|v| v.to_string()).collect::<Vec<_>>();
    (s, t, k.join(","))
}

#[test]
fn register_depth_pngs_prints_json_and_writes_aligned_ply() {
    require_test_data!();
    let dir = tempfile::tempdir().unwrap();
    let aligned = dir.path().join("aligned.ply");
    let out = gpcr()
        .args([
            "register",
            "--format",
            "json",
            "--intrinsics",
            "585,585,320,240",
            "--depth-scale",
            "1000",
            "--seed",
            "3",
        ])
        .arg(frame_path(100, "depth.png"))
        .arg(frame_path(150, "depth.png"))
        .arg("--write-aligned")
        .arg(&aligned)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let r = &doc["result"];
    assert_eq!(r["success"], true);
    assert_eq!(r["seed"], 3);
    assert_eq!(doc["source"]["load"]["format"], "depth_png");
    let rows: [[f64; 4]; 4] = serde_json::from_value(r["transform"].clone()).unwrap();
    let (re, te) = pose_errors(&as_matrix(&rows), &frame_gt(100, 150));
    assert!(re < 3.0 && te < 0.08, "{re} deg {te} m");
    for key in
        ["inliers", "inlier_ratio", "fitness", "inlier_rmse", "correspondences", "timings", "params", "voxel"]
    {
        assert!(!r[key].is_null(), "result lacks {key}");
    }
    // The aligned file holds both clouds, readable by the project's own reader.
    let (merged, _) = gpcr::cloud::io::read_cloud(&aligned, &Default::default()).unwrap();
    let n = doc["source"]["load"]["sanitize"]["points_out"].as_u64().unwrap()
        + doc["target"]["load"]["sanitize"]["points_out"].as_u64().unwrap();
    assert_eq!(merged.len() as u64, n);
    assert!(merged.colors.is_some());
}

#[test]
fn readable_summary_by_default() {
    require_test_data!();
    let out = gpcr()
        .args(["register", "--intrinsics", "585,585,320,240"])
        .arg(frame_path(0, "depth.png"))
        .arg(frame_path(20, "depth.png"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.starts_with("SUCCESS"), "{text}");
    assert!(text.contains("voxel   0.05 (auto)") && text.contains("transform (source -> target)"), "{text}");
}

#[test]
fn broken_inputs_give_coded_errors_naming_the_file() {
    // Synthetic files only: this runs in a lone clone.
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("broken.ply");
    std::fs::write(&bad, b"ply\nformat binary_little_endian 1.0\nelement vertex 100\nproperty float x\nproperty float y\nproperty float z\nend_header\n\x00\x00").unwrap();
    let out = gpcr().arg("register").arg(&bad).arg(&bad).output().unwrap();
    assert_eq!(out.status.code(), Some(3), "invalid_point_cloud exits with 3");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("broken.ply") && err.contains("invalid_point_cloud"), "{err}");

    let out = gpcr().arg("register").arg(dir.path().join("missing.ply")).arg(&bad).output().unwrap();
    assert_eq!(out.status.code(), Some(4), "not_found exits with 4");

    // A depth PNG without intrinsics says what is missing: invalid_argument exits with 2.
    let (s, t, _) = sample_pngs(dir.path(), 5);
    let out = gpcr().arg("register").arg(&s).arg(&t).output().unwrap();
    assert_eq!(out.status.code(), Some(2), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("--intrinsics"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );

    let out = gpcr().args(["register", "a.ply", "b.ply", "--set", "no_such_knob=1"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("no_such_knob"));
}

#[test]
fn exit_codes_8_for_an_untrusted_result_and_7_for_a_failed_write() {
    // The synthetic room against a flat floor tile: it runs, and no pose is trusted.
    let dir = tempfile::tempdir().unwrap();
    let (room, partner, k) = sample_pngs(dir.path(), 6);
    let floor: Vec<[f32; 3]> =
        (0..4000).map(|i| [(i % 80) as f32 * 0.02, (i / 80) as f32 * 0.02, 1.5]).collect();
    let tile = dir.path().join("floor.ply");
    std::fs::write(&tile, encode_ply(&gpcr::cloud::PointCloud::from_points(floor))).unwrap();
    let out = gpcr()
        .args(["register", "--format", "json", "--intrinsics", &k])
        .arg(&room)
        .arg(&tile)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(8), "{}", String::from_utf8_lossy(&out.stderr));
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(doc["result"]["success"], false);
    assert!(doc["result"]["reason"].as_str().is_some_and(|r| !r.is_empty()), "{doc}");
    // The same room against its partner view: trusted, exit 0.
    let out = gpcr().args(["register", "--intrinsics", &k]).arg(&room).arg(&partner).output().unwrap();
    assert_eq!(out.status.code(), Some(0), "{}", String::from_utf8_lossy(&out.stdout));
    // The aligned clouds cannot be written (a file stands where the folder should be):
    // io_error, exit 7, the path named.
    std::fs::write(dir.path().join("a-file"), b"").unwrap();
    let nowhere = dir.path().join("a-file/aligned.ply");
    let out = gpcr()
        .args(["register", "--intrinsics", &k])
        .arg(&room)
        .arg(&partner)
        .arg("--write-aligned")
        .arg(&nowhere)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(7), "{}", String::from_utf8_lossy(&out.stderr));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("io_error") && err.contains("a-file/aligned.ply"), "{err}");
}

/// A pairs folder in the layout of shared/bench/rgbd_pairs.py, built from real frames.
fn write_pairs(root: &Path, pairs: &[(usize, usize)]) {
    let mut tsv = String::from("id\tsource_frame\ttarget_frame\trot_deg\ttrans_m\n");
    for (k, &(s, t)) in pairs.iter().enumerate() {
        let id = format!("{k:03}");
        let dir = root.join(&id);
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::write(dir.join("source.ply"), encode_ply(&frame_cloud(s))).unwrap();
        std::fs::write(dir.join("target.ply"), encode_ply(&frame_cloud(t))).unwrap();
        std::fs::write(dir.join("camera.json"), r#"{"fx": 585.0, "fy": 585.0, "cx": 320.0, "cy": 240.0, "width": 640, "height": 480, "depth_scale": 1000.0}"#).unwrap();
        let gt = frame_gt(s, t);
        let rows: Vec<String> = (0..4)
            .map(|i| (0..4).map(|j| format!("{:.9}", gt[(i, j)])).collect::<Vec<_>>().join(" "))
            .collect();
        std::fs::write(dir.join("gt.txt"), rows.join("\n")).unwrap();
        tsv.push_str(&format!("{id}\t{s}\t{t}\t0\t0\n"));
    }
    std::fs::write(root.join("pairs.tsv"), tsv).unwrap();
}

#[test]
fn eval_writes_one_scored_line_per_pair() {
    require_test_data!();
    let dir = tempfile::tempdir().unwrap();
    let pairs = dir.path().join("pairs");
    write_pairs(&pairs, &[(0, 50), (100, 150), (300, 350)]);
    // A fourth listed pair whose files are missing must become an error line, not a crash.
    let mut tsv = std::fs::read_to_string(pairs.join("pairs.tsv")).unwrap();
    tsv.push_str("003\t0\t0\t0\t0\n");
    std::fs::write(pairs.join("pairs.tsv"), tsv).unwrap();
    std::fs::create_dir_all(pairs.join("003")).unwrap();
    std::fs::copy(pairs.join("000/gt.txt"), pairs.join("003/gt.txt")).unwrap();
    let results = dir.path().join("results.jsonl");
    let out = gpcr().arg("eval").arg(&pairs).arg("--out").arg(&results).arg("--summary").output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let lines: Vec<serde_json::Value> = std::fs::read_to_string(&results)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(lines.len(), 4);
    for (k, l) in lines.iter().take(3).enumerate() {
        assert_eq!(l["id"], format!("{k:03}"));
        assert!(l["seconds"].as_f64().unwrap() > 0.0);
        let rows: [[f64; 4]; 4] = serde_json::from_value(l["transform"].clone()).unwrap();
        let gt = gpcr::eval::read_matrix(&pairs.join(format!("{k:03}/gt.txt"))).unwrap();
        let (re, te) = pose_errors(&as_matrix(&rows), &gt);
        assert!(re < 5.0 && te < 0.1, "pair {k}: {re} deg {te} m");
    }
    assert!(lines[3]["error"].as_str().unwrap().contains("not_found"), "{}", lines[3]);
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("pairs 4  failed 1") && text.contains("RR(15deg,30cm)  75.0"), "{text}");
}

#[test]
fn eval_generates_images_per_pair_with_the_generator() {
    require_test_data!();
    // Tiny random SD + ControlNet: the generated views feed the fusion of every pair, images
    // land in one folder per pair, and ground truth still holds.
    let dir = tempfile::tempdir().unwrap();
    let pairs = dir.path().join("pairs");
    write_pairs(&pairs, &[(100, 150), (300, 350)]);
    let tiny = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/generate/tiny");
    let (results, images) = (dir.path().join("results.jsonl"), dir.path().join("images"));
    let out = gpcr()
        .arg("eval")
        .arg(&pairs)
        .arg("--out")
        .arg(&results)
        .arg("--sd")
        .arg(tiny.join("sd"))
        .arg("--controlnet")
        .arg(tiny.join("controlnet"))
        .args(["--image-source", "generated", "--gen-width", "32", "--gen-height", "24", "--steps", "1"])
        .arg("--write-images")
        .arg(&images)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = std::fs::read_to_string(&results).unwrap();
    for (k, line) in text.lines().enumerate() {
        let l: serde_json::Value = serde_json::from_str(line).unwrap();
        assert_eq!(l["generation"]["ran"], true, "{l}");
        assert_eq!(l["fusion"]["image_source"], "generated", "{l}");
        let rows: [[f64; 4]; 4] = serde_json::from_value(l["transform"].clone()).unwrap();
        let gt = gpcr::eval::read_matrix(&pairs.join(format!("{k:03}/gt.txt"))).unwrap();
        let (re, te) = pose_errors(&as_matrix(&rows), &gt);
        assert!(re < 5.0 && te < 0.1, "pair {k}: {re} deg {te} m");
        let canvas = image::open(images.join(format!("{k:03}/canvas.png"))).unwrap();
        assert_eq!((canvas.width(), canvas.height()), (32, 48));
    }
}

/// `gpcr sample`: a seeded synthetic pair that `gpcr register` aligns to its own ground truth.
#[test]
fn sample_writes_a_pair_that_registers_to_its_ground_truth() {
    let dir = tempfile::tempdir().unwrap();
    let out = gpcr().args(["sample", "--seed", "1", "--color"]).arg(dir.path()).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    for f in [
        "source.depth.png",
        "target.depth.png",
        "source.color.png",
        "target.color.png",
        "intrinsics.txt",
        "camera.json",
        "gt.txt",
        "sample.json",
    ] {
        assert!(dir.path().join(f).is_file(), "sample wrote no {f}");
    }
    // Deterministic: the same seed writes the same bytes.
    let again = tempfile::tempdir().unwrap();
    assert!(gpcr().args(["sample", "--seed", "1"]).arg(again.path()).output().unwrap().status.success());
    let read = |d: &Path, f: &str| std::fs::read(d.join(f)).unwrap();
    assert_eq!(read(dir.path(), "source.depth.png"), read(again.path(), "source.depth.png"));
    assert_eq!(read(dir.path(), "gt.txt"), read(again.path(), "gt.txt"));
    assert!(!again.path().join("source.color.png").exists(), "colour only when asked");
    let info: serde_json::Value = serde_json::from_slice(&read(dir.path(), "sample.json")).unwrap();
    let gt: [[f64; 4]; 4] = serde_json::from_value(info["transform"].clone()).unwrap();
    let d = dir.path();
    let out = gpcr()
        .args(["register", "--format", "json", "--intrinsics", "585,585,320,240", "--depth-scale", "1000"])
        .arg(d.join("source.depth.png"))
        .arg(d.join("target.depth.png"))
        .arg("--source-color")
        .arg(d.join("source.color.png"))
        .arg("--target-color")
        .arg(d.join("target.color.png"))
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let rows: [[f64; 4]; 4] = serde_json::from_value(doc["result"]["transform"].clone()).unwrap();
    let (re, te) = pose_errors(&as_matrix(&rows), &as_matrix(&gt));
    assert!(re < 2.0 && te < 0.05, "sample pair registered {re} deg {te} m from its ground truth");
}

#[test]
fn a_voxel_that_keeps_too_many_descriptor_points_is_refused_before_matching() {
    // 5 mm on a 640 x 480 frame kept ~270 000 points: matching them took 393 s and 6.5 GB.
    let dir = tempfile::tempdir().unwrap();
    let (s, t, k) = sample_pngs(dir.path(), 6);
    let out =
        gpcr().args(["register", "--intrinsics", &k, "--voxel", "0.005"]).arg(&s).arg(&t).output().unwrap();
    assert_eq!(out.status.code(), Some(2), "{}", String::from_utf8_lossy(&out.stderr));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("max_descriptor_points = 60000") && err.contains("use a voxel of at least"),
        "{err}"
    );
}

/// Every trained backend of the table has its flag, its setting and its source; asked for
/// without weights, the refusal says which flag loads it.
#[test]
fn the_weight_flags_are_the_table_of_backends() {
    let out = gpcr().args(["models", "sources"]).output().unwrap();
    let sources = String::from_utf8_lossy(&out.stdout);
    let help =
        String::from_utf8_lossy(&gpcr().args(["register", "--help"]).output().unwrap().stdout).to_string();
    for (s, w) in gpcr::features::backends::with_weights() {
        let (name, flag) = (s.backend.to_string(), format!("--{}", s.backend.to_string().replace('_', "-")));
        assert!(
            sources.contains(&format!("Load: {flag} ")) && sources.contains(&format!("models.{name} = ")),
            "{sources}"
        );
        assert!(sources.contains(w.provenance.split_whitespace().next().unwrap()), "{sources}");
        assert!(help.contains(&format!("{flag} <")), "{flag} missing from register --help");
    }
    let dir = tempfile::tempdir().unwrap();
    let (s, t, k) = sample_pngs(dir.path(), 6);
    let out = gpcr()
        .args(["register", "--intrinsics", &k, "--image-source", "color", "--image-features", "xfeat"])
        .arg(&s)
        .arg(&t)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_ne!(out.status.code(), Some(0), "{err}");
    assert!(err.contains("no XFeat weights configured: pass --xfeat FILE"), "{err}");
}

/// A GPU asked of a binary built without CUDA stops the start (server) or the run (CLI) with a
/// message naming the setting and how to get a CUDA build; an unknown device names the choices.
#[test]
fn a_device_this_build_cannot_drive_stops_the_start_naming_it() {
    if gpcr::device::HAS_CUDA {
        return loud_skip("a CUDA build may have the GPU this test asks for");
    }
    let serve =
        gpcr().args(["serve", "--bind", "127.0.0.1:0"]).env("GPCR_MODELS__DEVICE", "cuda").output().unwrap();
    let err = String::from_utf8_lossy(&serve.stderr);
    assert_eq!(serve.status.code(), Some(2), "{err}");
    assert!(
        err.contains("device cuda:0")
            && err.contains("built without CUDA")
            && err.contains("--features cuda"),
        "{err}"
    );
    let dir = tempfile::tempdir().unwrap();
    let (s, t, k) = sample_pngs(dir.path(), 1);
    let run =
        gpcr().args(["register", "--intrinsics", &k, "--device", "cuda:1"]).arg(&s).arg(&t).output().unwrap();
    let err = String::from_utf8_lossy(&run.stderr);
    assert_eq!(run.status.code(), Some(2), "{err}");
    assert!(err.contains("device cuda:1") && err.contains("built without CUDA"), "{err}");
    let bad =
        gpcr().args(["serve", "--bind", "127.0.0.1:0"]).env("GPCR_MODELS__DEVICE", "tpu").output().unwrap();
    let err = String::from_utf8_lossy(&bad.stderr);
    assert_eq!(bad.status.code(), Some(2), "{err}");
    assert!(err.contains("tpu") && err.contains("cuda:N"), "{err}");
    // The CPU, asked for by name, works.
    let cpu =
        gpcr().args(["register", "--intrinsics", &k, "--device", "cpu"]).arg(&s).arg(&t).output().unwrap();
    assert!(cpu.status.success(), "{}", String::from_utf8_lossy(&cpu.stderr));
}

/// `gpcr bench generation` on the tiny model: the JSON names the device and precision it ran
/// with, and the step took time; f16 runs too (a GPU's precision, slower on a CPU).
#[test]
fn bench_generation_reports_its_device_and_precision() {
    for dtype in ["f32", "f16"] {
        let out = gpcr()
            .args([
                "bench",
                "generation",
                "--view",
                "64",
                "--tiny",
                "--json",
                "--device",
                "cpu",
                "--dtype",
                dtype,
            ])
            .output()
            .unwrap();
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let doc: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
        let g = &doc["gpcr"];
        assert_eq!((g["device"].as_str(), g["dtype"].as_str()), (Some("cpu"), Some(dtype)), "{g}");
        assert!(g["seconds"].as_f64().unwrap() > 0.0, "{g}");
        assert_reports_its_machine(&doc["machine"]);
    }
}

/// A timing bench's `machine`: the CPU it ran on and the load average at its start and end.
fn assert_reports_its_machine(m: &serde_json::Value) {
    assert!(m["cpu"].as_str().is_some_and(|c| !c.is_empty()) && m["cores"].as_u64() >= Some(1), "{m}");
    for k in ["start", "end"] {
        let load = m["load_average"][k].as_array().unwrap_or_else(|| panic!("no {k} load: {m}"));
        assert_eq!(load.len(), 3, "{m}");
    }
}

/// `gpcr bench parity` (what bench/gpu/run.sh runs first on a GPU) with `device` and `dtypes`:
/// its JSON report.
fn parity(device: &str, dtypes: &str, fixtures: Option<&std::path::Path>) -> (i32, serde_json::Value) {
    let models = common::shared_models();
    let mut cmd = gpcr();
    cmd.args(["bench", "parity", "--json", "--device", device, "--dtype", dtypes, "--models"]).arg(&models);
    if let Some(f) = fixtures {
        cmd.arg("--fixtures").arg(f);
    }
    let out = cmd.output().unwrap();
    let doc = serde_json::from_slice(&out.stdout)
        .unwrap_or_else(|e| panic!("{e}: {}", String::from_utf8_lossy(&out.stderr)));
    (out.status.code().unwrap_or(-1), doc)
}

/// Every check of a parity report within its tolerance: the generator's 4 (DDIM and DPM latents
/// and images), ALIKE's 16 (4 sizes x 2 frames x descriptors and scores), XFeat's 5, DINOv2's 1,
/// for each precision.
fn assert_all_pass(doc: &serde_json::Value, precisions: usize) {
    let checks = doc["checks"].as_array().unwrap();
    assert_eq!(checks.len(), 26 * precisions, "{doc}");
    for c in checks {
        let (e, tol) = (c["rel_l2"].as_f64().unwrap(), c["tolerance"].as_f64().unwrap());
        assert!(c["pass"] == true && e < tol, "{c}");
    }
    assert_eq!(doc["failed"], 0, "{doc}");
}

#[test]
fn bench_parity_reproduces_the_references_on_the_cpu_and_catches_a_wrong_input() {
    require_test_models!();
    let (code, doc) = parity("cpu", "f32,f16", None);
    assert_eq!(code, 0, "{doc}");
    assert_all_pass(&doc, 2);
    assert_eq!(doc["device"], "cpu");
    assert!(doc["device_memory"]["total_bytes"].as_u64().unwrap() > 1 << 30, "{doc}");
    // Sabotage: the fixtures with ALIKE's two frames swapped fail those checks, and the exit code says so.
    let tmp = tempfile::tempdir().unwrap();
    let fixtures = tmp.path().join("fixtures");
    let src = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures");
    for part in ["generate", "learned", "dinov2"] {
        copy_tree(&src.join(part), &fixtures.join(part));
    }
    let a = fixtures.join("learned/alike");
    std::fs::rename(a.join("frame100_64x48.png"), a.join("swap.png")).unwrap();
    std::fs::rename(a.join("frame150_64x48.png"), a.join("frame100_64x48.png")).unwrap();
    std::fs::rename(a.join("swap.png"), a.join("frame150_64x48.png")).unwrap();
    let (code, doc) = parity("cpu", "f32", Some(&fixtures));
    assert_eq!(code, 1, "{doc}");
    let failed: Vec<&str> = doc["checks"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|c| c["pass"] == false)
        .map(|c| c["what"].as_str().unwrap())
        .collect();
    assert_eq!(failed.len(), 8, "ALIKE-T and -L, 2 frames, descriptors and scores: {failed:?}");
    assert!(failed.iter().all(|w| w.starts_with("alike-t/") || w.starts_with("alike-l/")), "{failed:?}");
}

#[test]
fn bench_parity_on_a_cuda_gpu_reproduces_the_references_in_every_precision() {
    if common::cuda_device().is_none() {
        return;
    }
    require_test_models!();
    let (code, doc) = parity("cuda", "f32,f16,bf16", None);
    assert_eq!(code, 0, "{doc}");
    assert_all_pass(&doc, 3);
    assert_eq!(doc["device"], "cuda:0");
}

fn copy_tree(from: &std::path::Path, to: &std::path::Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        if e.file_type().unwrap().is_dir() {
            copy_tree(&e.path(), &to.join(e.file_name()));
        } else {
            std::fs::copy(e.path(), to.join(e.file_name())).unwrap();
        }
    }
}

/// bench/gpu/run.sh's CPU dry run (what the GPU machine runs, on the tiny models): every step
/// completes, the parity checks pass, and the server step's 4 pairs were generated as one batch.
#[test]
fn the_gpu_script_dry_run_completes_every_step_on_the_cpu() {
    require_test_models!();
    if !have_program("python3") {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("gpu.json");
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    let run = Command::new(root.join("bench/gpu/run.sh"))
        .args(["--dry-run", "--out"])
        .arg(&out)
        .env("GPCR_BIN", env!("CARGO_BIN_EXE_gpcr"))
        .env("GPCR_GPU_MODELS", shared_models())
        .env("GPCR_GPU_PORT", free_port().to_string())
        .output()
        .unwrap();
    let log = String::from_utf8_lossy(&run.stderr);
    assert!(run.status.success(), "{log}");
    let doc: serde_json::Value = serde_json::from_slice(&std::fs::read(&out).unwrap()).unwrap();
    for name in ["parity", "features", "guided_step", "pipeline", "server"] {
        let s = &doc["steps"][name];
        assert!(s["rc"] == 0 && s.get("error").is_none() && s["result"].is_object(), "{name}: {s}\n{log}");
    }
    let r = |name: &str| &doc["steps"][name]["result"];
    assert_eq!(r("parity")["failed"], 0);
    assert_eq!(r("parity")["checks"].as_array().unwrap().len(), 2 * 26, "f32 and f16");
    assert!(r("guided_step")["gpcr"]["seconds"].as_f64().unwrap() > 0.0);
    let rows = r("pipeline")["gpcr"]["rows"].as_array().unwrap();
    assert_eq!(rows.iter().map(|r| r["batch"].as_u64().unwrap()).collect::<Vec<_>>(), vec![1, 2]);
    let server = r("server");
    assert_eq!(
        (server["counts"]["succeeded"].as_u64(), server["generation_ran"].as_u64()),
        (Some(4), Some(4))
    );
    let sum = server["gpcr_batch_size"]
        .as_array()
        .unwrap()
        .iter()
        .find(|l| l.as_str().unwrap().starts_with("gpcr_batch_size_sum"));
    assert!(sum.unwrap().as_str().unwrap().ends_with(" 4"), "{server}");
}

/// `gpcr bench finetune --tiny`: one timed training step, its JSON says what ran.
#[test]
fn bench_finetune_times_a_training_step_of_the_tiny_model() {
    let out = gpcr()
        .args(["bench", "finetune", "--tiny", "--view", "64", "--repeat", "1", "--json"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let doc: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let g = &doc["gpcr"];
    assert!(
        g["seconds"].as_f64().unwrap() > 0.0 && g["trainable_parameters"].as_u64().unwrap() > 100_000,
        "{g}"
    );
    assert_eq!((g["model"].as_str(), g["canvas"][0].as_u64()), (Some("tiny"), Some(128)));
    assert_reports_its_machine(&doc["machine"]);
    // In text the report's last line says what it ran on.
    let out = gpcr().args(["bench", "finetune", "--tiny", "--view", "64", "--repeat", "1"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    let last = text.lines().last().unwrap_or("");
    assert!(last.starts_with("machine: ") && last.contains("load average"), "{text}");
}
