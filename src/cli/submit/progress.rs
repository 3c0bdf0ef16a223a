//! One progress bar for a whole `gpcr submit` run: every pair's job percentage summed, with
//! the counts of finished and failed pairs and the retries so far.

use super::client::Tally;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

pub struct RunProgress<'a> {
    bar: ProgressBar,
    /// Each pair's percentage (100 once it ended, however it ended).
    percent: Mutex<Vec<f64>>,
    done: AtomicUsize,
    failed: AtomicUsize,
    tally: &'a Tally,
}

impl<'a> RunProgress<'a> {
    pub fn new(pairs: usize, tally: &'a Tally) -> Self {
        // Hidden when stderr is not a terminal (pipes, CI logs).
        let bar = ProgressBar::with_draw_target(Some(100 * pairs as u64), ProgressDrawTarget::stderr());
        bar.set_style(
            ProgressStyle::with_template("{bar:30} {percent:>3}%  {elapsed} elapsed, ~{eta} left  {msg}")
                .unwrap_or_else(|_| ProgressStyle::default_bar()),
        );
        let p = RunProgress {
            bar,
            percent: Mutex::new(vec![0.0; pairs]),
            done: 0.into(),
            failed: 0.into(),
            tally,
        };
        p.redraw();
        p
    }

    /// Pair `slot`'s job is at `percent`.
    pub fn set(&self, slot: usize, percent: f64) {
        if let Ok(mut all) = self.percent.lock() {
            all[slot] = percent.clamp(0.0, 100.0);
            self.bar.set_position(all.iter().sum::<f64>().round() as u64);
        }
        self.redraw();
    }

    /// Pair `slot` ended.
    pub fn finished(&self, slot: usize, ok: bool) {
        self.done.fetch_add(1, Ordering::Relaxed);
        if !ok {
            self.failed.fetch_add(1, Ordering::Relaxed);
        }
        self.set(slot, 100.0);
    }

    fn redraw(&self) {
        let n = self.percent.lock().map_or(0, |p| p.len());
        self.bar.set_message(format!(
            "{}/{n} pairs, {} failed, {} retries",
            self.done.load(Ordering::Relaxed),
            self.failed.load(Ordering::Relaxed),
            self.tally.totals().total()
        ));
    }

    pub fn clear(&self) {
        self.bar.finish_and_clear();
    }
}
