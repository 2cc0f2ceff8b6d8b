//! `se3 latency --plots DIR`: `latency_histograms.png` (every hop, end to end
//! and the baselines, log-spaced bins) and `jitter.png` (tick lateness and
//! end-to-end latency over the run).

use std::path::Path;

use anyhow::{Context, Result};
use plotters::prelude::*;

use super::analysis::{LatencyHist, StackTiming};
use super::baseline::Baselines;

/// What the plots are drawn from: the stack's series, the bare-transport baselines when
/// measured, and the command that produced them (the caption).
pub struct PlotInput<'a> {
    pub timing: &'a StackTiming,
    pub baselines: Option<&'a Baselines>,
    pub command: &'a str,
}

const SIZE: (u32, u32) = (1400, 900);

/// Log-spaced bins from 0.5 µs to 20 ms: (bin centre µs, fraction of samples).
fn density(h: &LatencyHist) -> Vec<(f64, f64)> {
    let n = h.hist.len().max(1) as f64;
    let (lo, hi, bins) = (0.5f64, 20_000.0f64, 120);
    let step = (hi / lo).ln() / bins as f64;
    (0..bins)
        .filter_map(|i| {
            let a = lo * (step * i as f64).exp();
            let b = lo * (step * (i + 1) as f64).exp();
            let c = h.hist.count_between((a * 1e3) as u64, (b * 1e3) as u64 - 1);
            (c > 0).then(|| ((a * b).sqrt(), c as f64 / n))
        })
        .collect()
}

fn draw_hists(path: &Path, m: &PlotInput) -> Result<(), Box<dyn std::error::Error>> {
    let root = BitMapBackend::new(path, SIZE).into_drawing_area();
    root.fill(&WHITE)?;
    let mut series: Vec<(String, &LatencyHist)> = m
        .timing
        .hops
        .iter()
        .map(|h| (h.name.to_string(), &h.total))
        .collect();
    series.push(("end to end".into(), &m.timing.end_to_end));
    if let Some(b) = m.baselines {
        series.push(("bare iceoryx2 hop 500 Hz".into(), &b.iceoryx_cadence));
        series.push(("bare iceoryx2 hop hot".into(), &b.iceoryx_hot));
        series.push(("bare UDS hop 500 Hz".into(), &b.uds_cadence));
    }
    let mut chart = ChartBuilder::on(&root)
        .margin(15)
        .caption(format!("se3 latency: {} ", m.command), ("sans-serif", 24))
        .x_label_area_size(45)
        .y_label_area_size(70)
        .build_cartesian_2d(
            (0.5f64..20_000f64).log_scale(),
            (1e-5f64..1.0f64).log_scale(),
        )?;
    chart
        .configure_mesh()
        .x_desc("latency [µs] (log)")
        .y_desc("fraction of samples per bin")
        .draw()?;
    for (i, (name, h)) in series.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        chart
            .draw_series(LineSeries::new(density(h), color.stroke_width(2)))?
            .label(name.clone())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2))
            });
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()?;
    root.present()?;
    Ok(())
}

fn draw_jitter(path: &Path, m: &PlotInput) -> Result<(), Box<dyn std::error::Error>> {
    let root = BitMapBackend::new(path, SIZE).into_drawing_area();
    root.fill(&WHITE)?;
    let panels = root.split_evenly((2, 1));
    let t_end = m
        .timing
        .lateness_series
        .last()
        .map_or(1.0, |p| p.0)
        .max(1e-3);
    for (panel, (title, data)) in panels.iter().zip([
        (
            "plant tick lateness vs absolute deadline [µs]",
            &m.timing.lateness_series,
        ),
        (
            "end to end, truth k → command k at plant [µs]",
            &m.timing.e2e_series,
        ),
    ]) {
        let ymax = data.iter().map(|p| p.1).fold(1.0, f64::max) * 1.1;
        let ymin = data.iter().map(|p| p.1).fold(0.0, f64::min);
        let mut chart = ChartBuilder::on(panel)
            .margin(10)
            .caption(title, ("sans-serif", 20))
            .x_label_area_size(35)
            .y_label_area_size(70)
            .build_cartesian_2d(0.0..t_end, ymin..ymax)?;
        chart.configure_mesh().x_desc("t [s]").draw()?;
        chart.draw_series(
            data.iter()
                .map(|&(t, v)| Circle::new((t, v), 1, BLUE.filled())),
        )?;
    }
    root.present()?;
    Ok(())
}

/// Writes both PNGs into `dir`.
pub fn write_all(dir: &Path, m: &PlotInput) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    draw_hists(&dir.join("latency_histograms.png"), m)
        .map_err(|e| anyhow::anyhow!("cannot draw the histograms: {e}"))?;
    draw_jitter(&dir.join("jitter.png"), m)
        .map_err(|e| anyhow::anyhow!("cannot draw the jitter plot: {e}"))?;
    Ok(())
}
