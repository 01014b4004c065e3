//! PNG plots of evaluation results, drawn with plotters.
//!
//! Text needs a TrueType font; plotters' pure-Rust glyph renderer reads it from
//! `VERISPACE_FONT` or Debian's DejaVu Sans (package `fonts-dejavu-core`).

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use anyhow::Context;
use plotters::prelude::*;

use crate::eval::ScalingPoint;

/// Where the font is read from when `VERISPACE_FONT` is not set.
const DEFAULT_FONT: &str = "/usr/share/fonts/truetype/dejavu/DejaVuSans.ttf";

/// Registers the font once for the process, as plotters' "sans-serif".
fn register_font() -> anyhow::Result<()> {
    static REGISTERED: OnceLock<Result<(), String>> = OnceLock::new();
    REGISTERED
        .get_or_init(|| {
            let path = std::env::var_os("VERISPACE_FONT")
                .map(PathBuf::from)
                .unwrap_or_else(|| PathBuf::from(DEFAULT_FONT));
            let bytes = std::fs::read(&path).map_err(|e| {
                format!(
                    "plot font {}: {e} (install fonts-dejavu-core or set VERISPACE_FONT)",
                    path.display()
                )
            })?;
            // plotters keeps the font for the life of the process.
            let bytes: &'static [u8] = Box::leak(bytes.into_boxed_slice());
            plotters::style::register_font("sans-serif", FontStyle::Normal, bytes)
                .map_err(|_| format!("{} is not a TrueType font", path.display()))
        })
        .clone()
        .map_err(anyhow::Error::msg)
}

/// Success rate (with its 95 % interval) and median step time over k, two panels side by
/// side, k on a log2 axis.
pub fn k_scaling(points: &[ScalingPoint], path: &Path) -> anyhow::Result<()> {
    anyhow::ensure!(!points.is_empty(), "no k-scaling cells to plot");
    register_font()?;
    let draw = || -> Result<(), Box<dyn std::error::Error>> {
        let root = BitMapBackend::new(path, (1000, 420)).into_drawing_area();
        root.fill(&WHITE)?;
        let (left, right) = root.split_horizontally(500);
        let max_k = points.iter().map(|p| p.k).max().unwrap_or(1) as f64;
        let x_range = 0.0..max_k.log2().max(1.0);
        let ticks = |x: &f64| format!("{}", 2f64.powf(*x).round());

        let mut chart = ChartBuilder::on(&left)
            .caption("VeriSpace success over k", ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(48)
            .build_cartesian_2d(x_range.clone(), 0.0..100.0)?;
        chart
            .configure_mesh()
            .x_desc("k (candidates)")
            .y_desc("success %")
            .x_labels(points.len())
            .x_label_formatter(&ticks)
            .draw()?;
        let xy = |p: &ScalingPoint| ((p.k as f64).log2(), 100.0 * p.success_rate);
        chart.draw_series(LineSeries::new(points.iter().map(xy), &BLUE))?;
        chart.draw_series(points.iter().map(|p| {
            let x = (p.k as f64).log2();
            ErrorBar::new_vertical(
                x,
                100.0 * p.ci95[0],
                100.0 * p.success_rate,
                100.0 * p.ci95[1],
                BLUE.filled(),
                8,
            )
        }))?;

        let max_ms = points.iter().map(|p| p.p50_step_ms).fold(1.0, f64::max) * 1.15;
        let mut chart = ChartBuilder::on(&right)
            .caption("median step time", ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(56)
            .build_cartesian_2d(x_range, 0.0..max_ms)?;
        chart
            .configure_mesh()
            .x_desc("k (candidates)")
            .y_desc("ms per step")
            .x_labels(points.len())
            .x_label_formatter(&ticks)
            .draw()?;
        chart.draw_series(LineSeries::new(
            points.iter().map(|p| ((p.k as f64).log2(), p.p50_step_ms)),
            &RED,
        ))?;
        chart.draw_series(
            points
                .iter()
                .map(|p| Circle::new(((p.k as f64).log2(), p.p50_step_ms), 4, RED.filled())),
        )?;
        root.present()?;
        Ok(())
    };
    draw()
        .map_err(|e| anyhow::anyhow!("{e}"))
        .with_context(|| format!("drawing {}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_k_scaling_plot_is_a_png() {
        let points: Vec<ScalingPoint> = [1usize, 2, 4, 8]
            .iter()
            .map(|&k| ScalingPoint {
                k,
                success_rate: 0.2 + 0.05 * k as f64,
                ci95: [0.1, 0.6],
                p50_step_ms: 10.0 * k as f64,
            })
            .collect();
        let path = std::env::temp_dir().join(format!("verispace-plot-{}.png", std::process::id()));
        k_scaling(&points, &path).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
        assert!(bytes.len() > 5_000, "{} bytes", bytes.len());
        std::fs::remove_file(&path).ok();
    }
}
