//! A synthetic RGB-D pair made by the project: a procedural room (walls, floor, ceiling) with
//! furniture (a table, a cabinet, a shelf, a sofa, a column, a ball) and textured surfaces,
//! ray-cast from two seeded camera poses into 16-bit depth frames (millimetres, Kinect-like
//! noise) and optional colour images, with the intrinsics and the ground-truth transform.
//! Everything is a function of the seed: the same seed gives the same bytes.
//!
//! World frame: z up, metres. Cameras follow the OpenCV convention of [`crate::camera`].

use crate::camera::Intrinsics;
use crate::error::{Error, Result};
use crate::register::Transform;
use nalgebra::{Matrix3, Vector3};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use std::path::{Path, PathBuf};

/// Depth units per metre in the written PNGs (millimetres, as 7-Scenes and the Kinect store).
pub const DEPTH_SCALE: f64 = 1000.0;
/// Farthest depth the virtual sensor reports, metres.
const MAX_RANGE: f64 = 8.0;

/// One rendered view.
#[derive(Debug, Clone)]
pub struct SampleFrame {
    /// Row-major depth in millimetres, 0 = no reading.
    pub depth_mm: Vec<u16>,
    /// Row-major RGB8, when colour was asked for.
    pub color: Option<Vec<u8>>,
    /// Camera-to-world pose.
    pub pose: Transform,
}

/// Two views of one room and what relates them.
#[derive(Debug, Clone)]
pub struct SamplePair {
    pub seed: u64,
    pub intrinsics: Intrinsics,
    pub source: SampleFrame,
    pub target: SampleFrame,
    /// Ground truth T_target_source: `p_target = T p_source` (camera frames).
    pub transform: Transform,
}

/// Which view of a pair.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum View {
    Source,
    Target,
}

impl View {
    pub fn as_str(self) -> &'static str {
        match self {
            View::Source => "source",
            View::Target => "target",
        }
    }
}

/// Surface patterns, each a function of the hit point.
#[derive(Debug, Clone, Copy)]
enum Texture {
    /// Floor boards along x, alternating tones with seams.
    Planks,
    /// Wall: base colour with a darker band (skirting) and soft vertical stripes.
    Stripes,
    /// Furniture: a checkerboard of two tones.
    Checker(f64),
    /// Plain colour with a little grain.
    Plain,
}

#[derive(Debug, Clone, Copy)]
struct Material {
    color: [f64; 3],
    texture: Texture,
}

/// Solids of the scene. Boxes may turn about z (yaw).
#[derive(Debug, Clone)]
enum Shape {
    /// The room: seen from inside.
    Room {
        min: Vector3<f64>,
        max: Vector3<f64>,
    },
    Block {
        center: Vector3<f64>,
        half: Vector3<f64>,
        yaw: f64,
    },
    Sphere {
        center: Vector3<f64>,
        radius: f64,
    },
    /// Vertical cylinder from z0 to z1.
    Column {
        center: Vector3<f64>,
        radius: f64,
        z0: f64,
        z1: f64,
    },
}

struct Object {
    shape: Shape,
    material: Material,
}

struct Hit {
    t: f64,
    normal: Vector3<f64>,
    material: Material,
    /// Which wall/face of the room, to give walls their own colours.
    face: usize,
    /// The room itself, not furniture.
    room: bool,
}

fn jitter(rng: &mut ChaCha8Rng, x: f64, spread: f64) -> f64 {
    x + rng.random_range(-spread..=spread)
}

/// The furnished room of a seed.
fn build_room(rng: &mut ChaCha8Rng) -> (Vec<Object>, Vector3<f64>) {
    let size = Vector3::new(jitter(rng, 5.0, 0.5), jitter(rng, 4.2, 0.4), jitter(rng, 2.7, 0.15));
    let mut objs = vec![Object {
        shape: Shape::Room { min: Vector3::zeros(), max: size },
        material: Material { color: [0.82, 0.78, 0.70], texture: Texture::Stripes },
    }];
    let block = |c: [f64; 3], h: [f64; 3], yaw: f64, color: [f64; 3], texture: Texture| Object {
        shape: Shape::Block { center: Vector3::from(c), half: Vector3::from(h), yaw },
        material: Material { color, texture },
    };
    // A table in the middle: top and four legs.
    let (tx, ty, tyaw) =
        (jitter(rng, size.x * 0.5, 0.3), jitter(rng, size.y * 0.55, 0.3), rng.random_range(-0.4..0.4));
    let (c, s) = (f64::cos(tyaw), f64::sin(tyaw));
    objs.push(block([tx, ty, 0.74], [0.8, 0.45, 0.03], tyaw, [0.55, 0.35, 0.2], Texture::Planks));
    for (lx, ly) in [(-0.72, -0.38), (0.72, -0.38), (-0.72, 0.38), (0.72, 0.38)] {
        let (px, py) = (tx + c * lx - s * ly, ty + s * lx + c * ly);
        objs.push(block([px, py, 0.355], [0.035, 0.035, 0.355], tyaw, [0.3, 0.2, 0.12], Texture::Plain));
    }
    // A cabinet against the back wall, a shelf with boards against the left wall.
    let cab_x = jitter(rng, size.x * 0.75, 0.3);
    objs.push(block(
        [cab_x, size.y - 0.3, 0.5],
        [0.5, 0.3, 0.5],
        0.0,
        [0.25, 0.45, 0.6],
        Texture::Checker(0.25),
    ));
    let shelf_y = jitter(rng, size.y * 0.45, 0.4);
    objs.push(block([0.2, shelf_y, 1.0], [0.2, 0.5, 1.0], 0.0, [0.6, 0.6, 0.55], Texture::Plain));
    for k in 0..4 {
        let z = 0.35 + 0.45 * k as f64;
        objs.push(block([0.46, shelf_y, z], [0.06, 0.45, 0.1], 0.0, [0.7, 0.2, 0.15], Texture::Checker(0.1)));
    }
    // A sofa: seat and back, by the right wall.
    let sofa_y = jitter(rng, size.y * 0.35, 0.3);
    objs.push(block(
        [size.x - 0.5, sofa_y, 0.22],
        [0.45, 0.9, 0.22],
        0.0,
        [0.3, 0.55, 0.3],
        Texture::Checker(0.3),
    ));
    objs.push(block(
        [size.x - 0.12, sofa_y, 0.6],
        [0.1, 0.9, 0.4],
        0.0,
        [0.25, 0.48, 0.25],
        Texture::Checker(0.3),
    ));
    // A column and a ball.
    objs.push(Object {
        shape: Shape::Column {
            center: Vector3::new(jitter(rng, size.x * 0.3, 0.2), jitter(rng, size.y * 0.8, 0.2), 0.0),
            radius: 0.18,
            z0: 0.0,
            z1: size.z,
        },
        material: Material { color: [0.85, 0.85, 0.85], texture: Texture::Stripes },
    });
    objs.push(Object {
        shape: Shape::Sphere { center: Vector3::new(tx, ty, 0.77 + 0.15), radius: 0.15 },
        material: Material { color: [0.9, 0.7, 0.1], texture: Texture::Checker(0.08) },
    });
    (objs, size)
}

/// Ray-slab intersection of an axis-aligned box in its own frame; (t, normal) of the entry
/// (outside) or the exit (inside = true).
fn slab(
    o: Vector3<f64>,
    d: Vector3<f64>,
    min: Vector3<f64>,
    max: Vector3<f64>,
    inside: bool,
) -> Option<(f64, Vector3<f64>)> {
    let (mut t0, mut t1) = (f64::NEG_INFINITY, f64::INFINITY);
    let (mut n0, mut n1) = (Vector3::zeros(), Vector3::zeros());
    for i in 0..3 {
        if d[i].abs() < 1e-12 {
            if o[i] < min[i] || o[i] > max[i] {
                return None;
            }
            continue;
        }
        let (mut a, mut b) = ((min[i] - o[i]) / d[i], (max[i] - o[i]) / d[i]);
        let mut na = Vector3::zeros();
        na[i] = -1.0;
        let mut nb = -na;
        if a > b {
            std::mem::swap(&mut a, &mut b);
            std::mem::swap(&mut na, &mut nb);
        }
        if a > t0 {
            t0 = a;
            n0 = na;
        }
        if b < t1 {
            t1 = b;
            n1 = nb;
        }
    }
    if t0 > t1 {
        return None;
    }
    if inside { (t1 > 1e-9).then_some((t1, -n1)) } else { (t0 > 1e-9).then_some((t0, n0)) }
}

fn intersect(obj: &Object, o: Vector3<f64>, d: Vector3<f64>) -> Option<(f64, Vector3<f64>, usize)> {
    match &obj.shape {
        Shape::Room { min, max } => {
            let (t, n) = slab(o, d, *min, *max, true)?;
            let face = (0..3).find(|&i| n[i].abs() > 0.5).unwrap_or(0) * 2 + usize::from(n.sum() < 0.0);
            Some((t, n, face))
        }
        Shape::Block { center, half, yaw } => {
            let (c, s) = (yaw.cos(), yaw.sin());
            let inv = Matrix3::new(c, s, 0.0, -s, c, 0.0, 0.0, 0.0, 1.0);
            let (lo, ld) = (inv * (o - center), inv * d);
            let (t, n) = slab(lo, ld, -half, *half, false)?;
            Some((t, inv.transpose() * n, 0))
        }
        Shape::Sphere { center, radius } => {
            let oc = o - center;
            let b = oc.dot(&d);
            let disc = b * b - (oc.norm_squared() - radius * radius);
            if disc < 0.0 {
                return None;
            }
            let t = -b - disc.sqrt();
            (t > 1e-9).then(|| (t, (o + d * t - center) / *radius, 0))
        }
        Shape::Column { center, radius, z0, z1 } => {
            let (ox, oy) = (o.x - center.x, o.y - center.y);
            let a = d.x * d.x + d.y * d.y;
            if a < 1e-12 {
                return None;
            }
            let b = ox * d.x + oy * d.y;
            let disc = b * b - a * (ox * ox + oy * oy - radius * radius);
            if disc < 0.0 {
                return None;
            }
            let t = (-b - disc.sqrt()) / a;
            let z = o.z + d.z * t;
            (t > 1e-9 && z >= *z0 && z <= *z1).then(|| {
                let p = o + d * t;
                (t, Vector3::new(p.x - center.x, p.y - center.y, 0.0) / *radius, 0)
            })
        }
    }
}

fn cast(objs: &[Object], o: Vector3<f64>, d: Vector3<f64>) -> Option<Hit> {
    let mut best: Option<Hit> = None;
    for obj in objs {
        if let Some((t, normal, face)) = intersect(obj, o, d)
            && best.as_ref().is_none_or(|b| t < b.t)
        {
            best = Some(Hit {
                t,
                normal,
                material: obj.material,
                face,
                room: matches!(obj.shape, Shape::Room { .. }),
            });
        }
    }
    best
}

/// A cheap deterministic hash of a lattice cell, in [0, 1).
fn cell_noise(x: i64, y: i64, z: i64) -> f64 {
    let mut h = (x as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (y as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ (z as u64).wrapping_mul(0x1656_67B1_9E37_79F9);
    h ^= h >> 31;
    h = h.wrapping_mul(0xBF58_476D_1CE4_E5B9);
    h ^= h >> 29;
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// Colours of the six room faces: x-, x+, y-, y+, floor, ceiling (face index = 2 axis + sign).
const WALLS: [[f64; 3]; 6] = [
    [0.80, 0.74, 0.62],
    [0.62, 0.72, 0.80],
    [0.78, 0.66, 0.70],
    [0.70, 0.78, 0.64],
    [0.60, 0.45, 0.30],
    [0.92, 0.92, 0.90],
];

fn shade(hit: &Hit, p: Vector3<f64>, d: Vector3<f64>) -> [u8; 3] {
    let (m, room) = (hit.material, hit.room);
    let mut base = if room { WALLS[hit.face] } else { m.color };
    let tone = match (m.texture, room && hit.face == 4) {
        (_, true) | (Texture::Planks, _) => {
            // Boards 15 cm wide with seams, each its own tone, grain along the board.
            let board = (p.y / 0.15).floor() as i64;
            let seam = (p.y / 0.15).fract() < 0.06;
            let offset = cell_noise(board, 0, 7) * 1.7;
            let plank = ((p.x + offset) / 1.2).floor() as i64;
            let grain = 0.06 * (p.x * 23.0 + 3.0 * cell_noise(board, plank, 1)).sin();
            if seam { 0.55 } else { 0.8 + 0.3 * cell_noise(board, plank, 3) + grain }
        }
        (Texture::Stripes, _) => {
            let u = p.x + p.y;
            let band = if p.z < 0.12 { 0.6 } else { 1.0 };
            band * (0.9 + 0.1 * (u * 9.0).sin())
                * (0.92 + 0.16 * cell_noise((u * 2.5) as i64, (p.z * 2.5) as i64, 11))
        }
        (Texture::Checker(size), _) => {
            let k = (p.x / size).floor() as i64 + (p.y / size).floor() as i64 + (p.z / size).floor() as i64;
            if k.rem_euclid(2) == 0 { 1.0 } else { 0.62 }
        }
        (Texture::Plain, _) => {
            0.95 + 0.1 * cell_noise((p.x * 40.0) as i64, (p.y * 40.0) as i64, (p.z * 40.0) as i64)
        }
    };
    if room && hit.face == 4 {
        base = [0.62, 0.44, 0.28];
    }
    // Posters on two walls: big flat patches of colour, good for colour-aided matching.
    if room && (hit.face == 1 || hit.face == 3) && p.z > 1.0 && p.z < 1.9 {
        let along = if hit.face == 1 { p.y } else { p.x };
        let k = (along / 0.7).floor() as i64;
        if (along / 0.7).fract() > 0.15 && k.rem_euclid(2) == 1 {
            base = [cell_noise(k, 1, 5), cell_noise(k, 2, 5), cell_noise(k, 3, 5)];
        }
    }
    let light = Vector3::new(0.3, 0.2, 0.93).normalize();
    let lambert = 0.55 + 0.45 * hit.normal.dot(&light).abs().max(hit.normal.dot(&-d).abs() * 0.6);
    let f = |c: f64| ((c * tone * lambert).clamp(0.0, 1.0) * 255.0).round() as u8;
    [f(base[0]), f(base[1]), f(base[2])]
}

/// Camera-to-world pose looking from `eye` at `at` (OpenCV axes: z forward, y down).
fn look_at(eye: Vector3<f64>, at: Vector3<f64>) -> Transform {
    let z = (at - eye).normalize();
    let x = z.cross(&Vector3::z()).normalize();
    let y = z.cross(&x);
    let mut t = Transform::identity();
    for i in 0..3 {
        t[(i, 0)] = x[i];
        t[(i, 1)] = y[i];
        t[(i, 2)] = z[i];
        t[(i, 3)] = eye[i];
    }
    t
}

fn render(objs: &[Object], k: &Intrinsics, pose: &Transform, color: bool, seed: u64) -> SampleFrame {
    let (w, h) = (k.width as usize, k.height as usize);
    let r = pose.fixed_view::<3, 3>(0, 0).into_owned();
    let o = Vector3::new(pose[(0, 3)], pose[(1, 3)], pose[(2, 3)]);
    let rows: Vec<(Vec<u16>, Vec<u8>)> = (0..h)
        .into_par_iter()
        .map(|v| {
            // Each row has its own noise stream, so the result does not depend on the threads.
            let mut rng = ChaCha8Rng::seed_from_u64(seed ^ ((v as u64) << 20));
            let mut depth = vec![0u16; w];
            let mut rgb = if color { vec![0u8; w * 3] } else { Vec::new() };
            for u in 0..w {
                let ray = Vector3::new((u as f64 - k.cx) / k.fx, (v as f64 - k.cy) / k.fy, 1.0);
                let d = (r * ray).normalize();
                let Some(hit) = cast(objs, o, d) else { continue };
                let p = o + d * hit.t;
                let z = hit.t / ray.norm();
                // Kinect-like axial noise (grows with z^2); grazing surfaces lose readings.
                let grazing = hit.normal.dot(&d).abs();
                let noise: f64 =
                    (rng.random::<f64>() + rng.random::<f64>() + rng.random::<f64>() - 1.5) * 2.0;
                let z_noisy = z + noise * 0.0012 * z * z;
                if z < MAX_RANGE && grazing > 0.08 {
                    depth[u] = (z_noisy * DEPTH_SCALE).round().clamp(1.0, 65535.0) as u16;
                }
                if color {
                    rgb[u * 3..u * 3 + 3].copy_from_slice(&shade(&hit, p, d));
                }
            }
            (depth, rgb)
        })
        .collect();
    let mut depth_mm = Vec::with_capacity(w * h);
    let mut rgb = Vec::with_capacity(if color { w * h * 3 } else { 0 });
    for (d, c) in rows {
        depth_mm.extend(d);
        rgb.extend(c);
    }
    SampleFrame { depth_mm, color: color.then_some(rgb), pose: *pose }
}

/// The pair of a seed: a 640 x 480 Kinect-like camera (585, 585, 320, 240), the source view
/// from one side of the room, the target view moved by 20-40 cm and turned by 10-20 degrees.
pub fn sample_pair(seed: u64, color: bool) -> SamplePair {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (objs, size) = build_room(&mut rng);
    let k = Intrinsics { fx: 585.0, fy: 585.0, cx: 320.0, cy: 240.0, width: 640, height: 480 };
    let eye = Vector3::new(
        jitter(&mut rng, size.x * 0.5, 0.4),
        jitter(&mut rng, 0.5, 0.15),
        jitter(&mut rng, 1.5, 0.15),
    );
    let at = Vector3::new(jitter(&mut rng, size.x * 0.55, 0.4), size.y * 0.75, jitter(&mut rng, 0.8, 0.1));
    let src_pose = look_at(eye, at);
    // Target: move sideways and forward, turn toward a neighbouring point of interest.
    let step =
        Vector3::new(rng.random_range(0.15..0.3), rng.random_range(0.1..0.25), rng.random_range(-0.08..0.08));
    let sign = if rng.random::<bool>() { 1.0 } else { -1.0 };
    let turn = Vector3::new(
        sign * rng.random_range(0.6..1.1),
        rng.random_range(-0.2..0.2),
        rng.random_range(-0.15..0.15),
    );
    let tgt_pose = look_at(eye + Vector3::new(sign * step.x, step.y, step.z), at + turn);
    let noise_seed = rng.random::<u64>();
    let source = render(&objs, &k, &src_pose, color, noise_seed);
    let target = render(&objs, &k, &tgt_pose, color, noise_seed ^ 0x5EED);
    let transform = tgt_pose.try_inverse().unwrap_or_else(Transform::identity) * src_pose;
    SamplePair { seed, intrinsics: k, source, target, transform }
}

fn rows(t: &Transform) -> [[f64; 4]; 4] {
    std::array::from_fn(|i| std::array::from_fn(|j| t[(i, j)]))
}

impl SamplePair {
    pub fn frame(&self, view: View) -> &SampleFrame {
        match view {
            View::Source => &self.source,
            View::Target => &self.target,
        }
    }

    /// The view's depth as a 16-bit greyscale PNG (millimetres).
    pub fn depth_png(&self, view: View) -> Vec<u8> {
        let (w, h) = (self.intrinsics.width, self.intrinsics.height);
        let bytes: Vec<u8> = self.frame(view).depth_mm.iter().flat_map(|d| d.to_ne_bytes()).collect();
        encode_png(&bytes, w, h, png_color::L16)
    }

    /// The view's colour image as an RGB PNG, when the pair was rendered in colour.
    pub fn color_png(&self, view: View) -> Option<Vec<u8>> {
        let (w, h) = (self.intrinsics.width, self.intrinsics.height);
        self.frame(view).color.as_ref().map(|c| encode_png(c, w, h, png_color::Rgb8))
    }

    /// File names of the pair, as [`SamplePair::write`] writes them.
    pub fn file_names(&self) -> Vec<String> {
        let mut names = vec!["source.depth.png".to_string(), "target.depth.png".to_string()];
        if self.source.color.is_some() {
            names.extend(["source.color.png".to_string(), "target.color.png".to_string()]);
        }
        names
            .extend(["intrinsics.txt", "camera.json", "gt.txt", "sample.json"].into_iter().map(String::from));
        names
    }

    /// What a reader needs besides the images: intrinsics, depth scale, ground truth, poses.
    pub fn info(&self) -> serde_json::Value {
        let k = &self.intrinsics;
        serde_json::json!({
            "seed": self.seed,
            "intrinsics": [k.fx, k.fy, k.cx, k.cy],
            "width": k.width,
            "height": k.height,
            "depth_scale": DEPTH_SCALE,
            "transform": rows(&self.transform),
            "transform_means": "p_target = T p_source (camera frames, metres, row-major)",
            "source_pose": rows(&self.source.pose),
            "target_pose": rows(&self.target.pose),
            "files": self.file_names(),
            "made_by": "gpcr sample (procedural room, seeded)",
        })
    }

    /// `4x4` row-major matrix as text, one row a line.
    pub fn transform_text(&self) -> String {
        rows(&self.transform)
            .iter()
            .map(|r| r.iter().map(|v| format!("{v:.9}")).collect::<Vec<_>>().join(" "))
            .collect::<Vec<_>>()
            .join("\n")
            + "\n"
    }

    /// Write the pair's files into `dir` (created when missing); the paths written.
    pub fn write(&self, dir: &Path) -> Result<Vec<PathBuf>> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, &e))?;
        let k = &self.intrinsics;
        let mut files: Vec<(String, Vec<u8>)> = vec![
            ("source.depth.png".into(), self.depth_png(View::Source)),
            ("target.depth.png".into(), self.depth_png(View::Target)),
        ];
        for view in [View::Source, View::Target] {
            if let Some(png) = self.color_png(view) {
                files.push((format!("{}.color.png", view.as_str()), png));
            }
        }
        files.push(("intrinsics.txt".into(), format!("{},{},{},{}\n", k.fx, k.fy, k.cx, k.cy).into_bytes()));
        // The pair-folder convention of `gpcr eval` and `gpcr submit` (as `rgbd_pairs.py` writes it).
        let camera = serde_json::json!({
            "fx": k.fx, "fy": k.fy, "cx": k.cx, "cy": k.cy,
            "width": k.width, "height": k.height, "depth_scale": DEPTH_SCALE,
        });
        files.push(("camera.json".into(), camera.to_string().into_bytes()));
        files.push(("gt.txt".into(), self.transform_text().into_bytes()));
        let json = serde_json::to_vec_pretty(&self.info()).map_err(|e| Error::internal(e.to_string()))?;
        files.push(("sample.json".into(), json));
        let mut out = Vec::new();
        for (name, bytes) in files {
            let path = dir.join(name);
            std::fs::write(&path, bytes).map_err(|e| Error::io(&path, &e))?;
            out.push(path);
        }
        Ok(out)
    }
}

mod png_color {
    pub use image::ExtendedColorType::{L16, Rgb8};
}

fn encode_png(bytes: &[u8], w: u32, h: u32, color: image::ExtendedColorType) -> Vec<u8> {
    use image::ImageEncoder;
    let mut out = Vec::new();
    // Encoding an in-memory buffer of the right size cannot fail.
    let _ = image::codecs::png::PngEncoder::new(&mut out).write_image(bytes, w, h, color);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn same_seed_same_pair_and_a_sane_transform() {
        let a = sample_pair(3, true);
        let b = sample_pair(3, true);
        assert_eq!(a.source.depth_mm, b.source.depth_mm);
        assert_eq!(a.target.color, b.target.color);
        assert_ne!(sample_pair(4, false).source.depth_mm, a.source.depth_mm);
        let valid = a.source.depth_mm.iter().filter(|&&d| d > 0).count();
        assert!(valid > 250_000, "most pixels see the room: {valid}");
        let r = a.transform.fixed_view::<3, 3>(0, 0).into_owned();
        assert!((r.determinant() - 1.0).abs() < 1e-9);
        let angle = ((r.trace() - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees();
        let shift = a.transform.fixed_view::<3, 1>(0, 3).norm();
        assert!((3.0..40.0).contains(&angle) && (0.05..0.8).contains(&shift), "{angle} deg, {shift} m");
    }

    #[test]
    fn pngs_read_back_as_depth() {
        let p = sample_pair(1, false);
        let png = p.depth_png(View::Source);
        let img = image::load_from_memory(&png).unwrap().into_luma16();
        assert_eq!(img.dimensions(), (640, 480));
        assert_eq!(img.get_pixel(320, 240).0[0], p.source.depth_mm[240 * 640 + 320]);
        assert!(p.color_png(View::Source).is_none());
    }
}
