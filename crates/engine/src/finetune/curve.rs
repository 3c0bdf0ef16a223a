//! The loss curve as a PNG: training loss per step (grey) and its running mean (blue), the
//! validation loss (orange dots joined), on a log scale, steps left to right. No text: the
//! numbers are in `log.jsonl`; the picture is for seeing whether it goes down.

use super::StepLog;
use crate::error::Result;
use image::{Rgb, RgbImage};
use std::path::Path;

const W: u32 = 640;
const H: u32 = 360;
const MARGIN: f64 = 24.0;

pub fn write(path: &Path, log: &[StepLog]) -> Result<()> {
    let png = crate::preview::encode_png(&draw(log));
    crate::files::replace_file_bytes(path, &png)
}

fn draw(log: &[StepLog]) -> RgbImage {
    let mut img = RgbImage::from_pixel(W, H, Rgb([252, 252, 252]));
    let values = log.iter().map(|l| l.loss).chain(log.iter().filter_map(|l| l.val_loss));
    let (lo, hi) = values
        .filter(|v| *v > 0.0 && v.is_finite())
        .fold((f64::INFINITY, 0f64), |(a, b), v| (a.min(v), b.max(v)));
    let axes = Rgb([120, 120, 120]);
    line(&mut img, (MARGIN, H as f64 - MARGIN), (W as f64 - MARGIN, H as f64 - MARGIN), axes);
    line(&mut img, (MARGIN, MARGIN), (MARGIN, H as f64 - MARGIN), axes);
    if log.is_empty() || !lo.is_finite() {
        return img;
    }
    let (first, last) = (log[0].step as f64, log[log.len() - 1].step.max(log[0].step + 1) as f64);
    let (llo, lhi) = (lo.ln(), hi.ln().max(lo.ln() + 1e-6));
    let at = |step: u64, v: f64| {
        let x = MARGIN + (step as f64 - first) / (last - first) * (W as f64 - 2.0 * MARGIN);
        let y = H as f64 - MARGIN - (v.max(lo).ln() - llo) / (lhi - llo) * (H as f64 - 2.0 * MARGIN);
        (x, y)
    };
    let polyline = |img: &mut RgbImage, pts: &[(f64, f64)], c: Rgb<u8>| {
        for w in pts.windows(2) {
            line(img, w[0], w[1], c);
        }
    };
    let raw: Vec<_> = log.iter().map(|l| at(l.step, l.loss)).collect();
    polyline(&mut img, &raw, Rgb([190, 190, 190]));
    let k = (log.len() / 20).max(1);
    let smooth: Vec<_> = (0..log.len())
        .map(|i| {
            let s = &log[i.saturating_sub(k - 1)..=i];
            at(log[i].step, s.iter().map(|l| l.loss).sum::<f64>() / s.len() as f64)
        })
        .collect();
    polyline(&mut img, &smooth, Rgb([0, 110, 255]));
    let val: Vec<_> = log.iter().filter_map(|l| l.val_loss.map(|v| at(l.step, v))).collect();
    polyline(&mut img, &val, Rgb([255, 140, 0]));
    for (x, y) in val {
        for dx in -2..=2 {
            for dy in -2..=2 {
                put(&mut img, x + dx as f64, y + dy as f64, Rgb([255, 140, 0]));
            }
        }
    }
    img
}

fn put(img: &mut RgbImage, x: f64, y: f64, c: Rgb<u8>) {
    if x >= 0.0 && y >= 0.0 && (x as u32) < img.width() && (y as u32) < img.height() {
        img.put_pixel(x as u32, y as u32, c);
    }
}

fn line(img: &mut RgbImage, a: (f64, f64), b: (f64, f64), c: Rgb<u8>) {
    let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
    for i in 0..=n {
        let t = i as f64 / n as f64;
        put(img, a.0 + t * (b.0 - a.0), a.1 + t * (b.1 - a.1), c);
    }
}
