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

/// The colours of the curves, in order.
const COLOURS: [RGBColor; 4] = [BLUE, RGBColor(0, 150, 70), RED, MAGENTA];

/// Success rate (with its 95 % interval) and median step time over k, two panels side by
/// side, k on a log2 axis: one curve per named method, with a legend.
pub fn k_scaling(curves: &[(String, Vec<ScalingPoint>)], path: &Path) -> anyhow::Result<()> {
    anyhow::ensure!(
        curves.iter().any(|(_, points)| !points.is_empty()),
        "no k-scaling cells to plot"
    );
    anyhow::ensure!(
        curves.len() <= COLOURS.len(),
        "{} k-scaling curves, at most {} can be told apart",
        curves.len(),
        COLOURS.len()
    );
    register_font()?;
    let points = || curves.iter().flat_map(|(_, points)| points);
    let draw = || -> Result<(), Box<dyn std::error::Error>> {
        let root = BitMapBackend::new(path, (1000, 420)).into_drawing_area();
        root.fill(&WHITE)?;
        let (left, right) = root.split_horizontally(500);
        let max_k = points().map(|p| p.k).max().unwrap_or(1) as f64;
        let x_range = 0.0..max_k.log2().max(1.0);
        let ticks = |x: &f64| format!("{}", 2f64.powf(*x).round());
        let x_labels = max_k.log2() as usize + 1;
        let log_k = |p: &ScalingPoint| (p.k as f64).log2();

        let mut chart = ChartBuilder::on(&left)
            .caption("success over k", ("sans-serif", 20))
            .margin(12)
            .x_label_area_size(36)
            .y_label_area_size(48)
            .build_cartesian_2d(x_range.clone(), 0.0..100.0)?;
        chart
            .configure_mesh()
            .x_desc("k (candidates)")
            .y_desc("success %")
            .x_labels(x_labels)
            .x_label_formatter(&ticks)
            .draw()?;
        for ((name, points), colour) in curves.iter().zip(COLOURS) {
            chart
                .draw_series(LineSeries::new(
                    points.iter().map(|p| (log_k(p), 100.0 * p.success_rate)),
                    colour,
                ))?
                .label(name.as_str())
                .legend(move |(x, y)| PathElement::new([(x, y), (x + 16, y)], colour));
            chart.draw_series(points.iter().map(|p| {
                ErrorBar::new_vertical(
                    log_k(p),
                    100.0 * p.ci95[0],
                    100.0 * p.success_rate,
                    100.0 * p.ci95[1],
                    colour.filled(),
                    8,
                )
            }))?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerRight)
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .label_font(("sans-serif", 14))
            .draw()?;

        let max_ms = points().map(|p| p.p50_step_ms).fold(1.0, f64::max) * 1.15;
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
            .x_labels(x_labels)
            .x_label_formatter(&ticks)
            .draw()?;
        for ((_, points), colour) in curves.iter().zip(COLOURS) {
            chart.draw_series(LineSeries::new(
                points.iter().map(|p| (log_k(p), p.p50_step_ms)),
                colour,
            ))?;
            chart.draw_series(
                points
                    .iter()
                    .map(|p| Circle::new((log_k(p), p.p50_step_ms), 4, colour.filled())),
            )?;
        }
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
        let curve = |offset: f64| -> Vec<ScalingPoint> {
            [1usize, 2, 4, 8]
                .iter()
                .map(|&k| ScalingPoint {
                    k,
                    success_rate: offset + 0.05 * k as f64,
                    ci95: [0.1, 0.6],
                    p50_step_ms: 10.0 * k as f64 * (1.0 + offset),
                })
                .collect()
        };
        let curves = [
            ("verispace".to_string(), curve(0.2)),
            ("medoid".into(), curve(0.1)),
        ];
        let path = std::env::temp_dir().join(format!("verispace-plot-{}.png", std::process::id()));
        k_scaling(&curves, &path).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
        assert!(bytes.len() > 5_000, "{} bytes", bytes.len());
        std::fs::remove_file(&path).ok();
        let five = vec![("m".to_string(), curve(0.1)); COLOURS.len() + 1];
        let err = k_scaling(&five, &path).unwrap_err();
        assert!(err.to_string().contains("at most 4"), "{err}");
        assert!(k_scaling(&[("m".into(), Vec::new())], &path).is_err());
    }
}
