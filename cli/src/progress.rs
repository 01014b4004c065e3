//! What the long-running commands share: their progress bar, and the trainers' running means
//! and warm-up schedule.

use indicatif::{ProgressBar, ProgressStyle};

/// A bar of `len` `unit`s with a message, elapsed time and estimate; hidden unless `show`.
pub fn bar(len: usize, show: bool, unit: &str) -> ProgressBar {
    let bar = if show {
        ProgressBar::new(len as u64)
    } else {
        ProgressBar::hidden()
    };
    bar.set_style(
        ProgressStyle::with_template(&format!(
            "{{bar:40}} {{pos}}/{{len}} {unit}  {{msg}}  [{{elapsed}} < {{eta}}]"
        ))
        .expect("literal template"),
    );
    bar
}

/// The learning rate at `step` (from 0): a linear warm-up over `warmup` steps to `lr`, then
/// constant.
pub fn warmup_lr(lr: f64, warmup: usize, step: usize) -> f64 {
    lr * ((step + 1) as f64 / warmup.max(1) as f64).min(1.0)
}

/// Means of the last [`RunningMeans::WINDOW`] steps' metrics.
#[derive(Default)]
pub struct RunningMeans<const N: usize> {
    recent: std::collections::VecDeque<[f32; N]>,
}

impl<const N: usize> RunningMeans<N> {
    pub const WINDOW: usize = 50;

    pub fn push(&mut self, values: [f32; N]) {
        if self.recent.len() == Self::WINDOW {
            self.recent.pop_front();
        }
        self.recent.push_back(values);
    }

    /// The means (zeros before the first step).
    pub fn mean(&self) -> [f32; N] {
        let n = self.recent.len().max(1) as f32;
        let mut out = [0.0; N];
        for values in &self.recent {
            for (o, v) in out.iter_mut().zip(values) {
                *o += v / n;
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn warm_up_then_constant() {
        assert!((warmup_lr(1e-3, 100, 0) - 1e-5).abs() < 1e-12);
        assert_eq!(warmup_lr(1e-3, 100, 99), 1e-3);
        assert_eq!(warmup_lr(1e-3, 100, 5000), 1e-3);
        assert_eq!(warmup_lr(1e-3, 0, 0), 1e-3);
    }

    #[test]
    fn means_cover_the_last_window_only() {
        let mut m = RunningMeans::<2>::default();
        assert_eq!(m.mean(), [0.0, 0.0]);
        for i in 0..RunningMeans::<2>::WINDOW {
            m.push([100.0, i as f32]);
        }
        for _ in 0..RunningMeans::<2>::WINDOW {
            m.push([1.0, 2.0]);
        }
        let [a, b] = m.mean();
        assert!((a - 1.0).abs() < 1e-5 && (b - 2.0).abs() < 1e-5, "{a} {b}");
    }
}
