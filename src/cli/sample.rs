//! `gpcr sample DIR`: a synthetic pair to try gpcr with nothing else at hand (two depth frames
//! of a procedural room, optionally coloured, with intrinsics and the ground truth).

use clap::Args;
use gpcr::error::Result;
use gpcr::synth::{DEPTH_SCALE, sample_pair};
use std::path::PathBuf;

#[derive(Args, Debug)]
pub struct SampleArgs {
    /// Folder to write into (created when missing).
    pub dir: PathBuf,
    /// Seed of the room and the camera poses: the same seed gives the same files.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Also write colour images (source.color.png, target.color.png).
    #[arg(long)]
    pub color: bool,
}

pub fn run(a: SampleArgs) -> Result<i32> {
    let pair = sample_pair(a.seed, a.color);
    let files = pair.write(&a.dir)?;
    for f in &files {
        println!("{}", f.display());
    }
    let k = &pair.intrinsics;
    let d = a.dir.display();
    let colors = if a.color {
        format!(" --source-color {d}/source.color.png --target-color {d}/target.color.png")
    } else {
        String::new()
    };
    eprintln!(
        "register it: gpcr register {d}/source.depth.png {d}/target.depth.png --intrinsics {},{},{},{} \
         --depth-scale {DEPTH_SCALE}{colors}   (ground truth in {d}/gt.txt)",
        k.fx, k.fy, k.cx, k.cy
    );
    Ok(0)
}
