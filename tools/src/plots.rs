//! `--plots DIR`: PNG figures that mirror the paper's (Fig. 1: position error
//! with and without integral action; Fig. 2: `|log R_e|` and `|log R_rᵀR|`),
//! plus the 3-D path against the reference.

use std::path::Path;

use plotters::prelude::*;

use crate::metrics::TickRecord;

type PlotResult = Result<(), Box<dyn std::error::Error>>;

const SIZE: (u32, u32) = (1200, 900);

/// Fig. 1: `ρ_r − ρ` per axis, with integral action and without, from
/// `t_from` on (0: the whole run as in the paper; later: the steady state,
/// where the offsets are centimetres).
pub fn position_errors(
    path: &Path,
    with_integral: &[TickRecord],
    without: &[TickRecord],
    t_from: f64,
) -> PlotResult {
    let root = BitMapBackend::new(path, SIZE).into_drawing_area();
    root.fill(&WHITE)?;
    let (title, body) = root.split_vertically(40);
    let caption = if t_from > 0.0 {
        format!("Position error ρ_r − ρ (NED) after t = {t_from} s, paper scenario")
    } else {
        "Position error ρ_r − ρ (NED), paper scenario".to_string()
    };
    title.titled(&caption, ("sans-serif", 26))?;
    let panels = body.split_evenly((3, 1));
    for (axis, panel) in panels.iter().enumerate() {
        let series = |recs: &[TickRecord]| -> Vec<(f64, f64)> {
            recs.iter()
                .filter(|r| r.t >= t_from)
                .map(|r| (r.t, r.rho_r[axis] - r.state.rho[axis]))
                .collect()
        };
        let (a, b) = (series(with_integral), series(without));
        let t_end = a.iter().chain(&b).map(|p| p.0).fold(t_from, f64::max);
        let lim = a.iter().chain(&b).map(|p| p.1.abs()).fold(0.01, f64::max) * 1.1;
        let mut chart = ChartBuilder::on(panel)
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(70)
            .caption(
                format!("{} error [m]", ["x", "y", "z"][axis]),
                ("sans-serif", 20),
            )
            .build_cartesian_2d(t_from..t_end, -lim..lim)?;
        chart.configure_mesh().x_desc("t [s]").draw()?;
        chart
            .draw_series(LineSeries::new(a, BLUE.stroke_width(2)))?
            .label("with integral action")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE.stroke_width(2)));
        chart
            .draw_series(LineSeries::new(b, RED.stroke_width(2)))?
            .label("without integral action")
            .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED.stroke_width(2)));
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .draw()?;
    }
    root.present()?;
    Ok(())
}

/// Fig. 2: `|log R_e|` and `|log R_rᵀR|` over time (log scale).
pub fn attitude_errors(path: &Path, recs: &[TickRecord]) -> PlotResult {
    let root = BitMapBackend::new(path, SIZE).into_drawing_area();
    root.fill(&WHITE)?;
    let t_end = recs.last().map_or(1.0, |r| r.t);
    let floor = 1e-7;
    let pts = |f: fn(&TickRecord) -> f64| -> Vec<(f64, f64)> {
        recs.iter().map(|r| (r.t, f(r).max(floor))).collect()
    };
    let (e, r) = (pts(|r| r.att_err_rad), pts(|r| r.att_ref_err_rad));
    let top = e.iter().chain(&r).map(|p| p.1).fold(floor, f64::max) * 2.0;
    let mut chart = ChartBuilder::on(&root)
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(80)
        .caption("Attitude errors, paper scenario", ("sans-serif", 26))
        .build_cartesian_2d(0.0..t_end, (floor..top).log_scale())?;
    chart
        .configure_mesh()
        .x_desc("t [s]")
        .y_desc("rad")
        .y_label_formatter(&|y| format!("{y:.0e}"))
        .draw()?;
    chart
        .draw_series(LineSeries::new(e, BLUE.stroke_width(2)))?
        .label("|log R_e|  (to the desired attitude R_r R_d)")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLUE.stroke_width(2)));
    chart
        .draw_series(LineSeries::new(r, RED.stroke_width(2)))?
        .label("|log R_rᵀR|  (to the reference attitude)")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], RED.stroke_width(2)));
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()?;
    root.present()?;
    Ok(())
}

/// The 3-D path against the reference (NED, z drawn up as altitude `−z`).
pub fn path_3d(path: &Path, recs: &[TickRecord]) -> PlotResult {
    let root = BitMapBackend::new(path, SIZE).into_drawing_area();
    root.fill(&WHITE)?;
    let all = recs.iter().flat_map(|r| [r.state.rho, r.rho_r]);
    let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
    for p in all {
        for i in 0..3 {
            lo[i] = lo[i].min(p[i]);
            hi[i] = hi[i].max(p[i]);
        }
    }
    let pad = |i: usize| 0.05 * (hi[i] - lo[i]).max(0.1);
    let mut chart = ChartBuilder::on(&root)
        .margin(20)
        .caption(
            "Path (blue) and reference (red); altitude = −z",
            ("sans-serif", 26),
        )
        .build_cartesian_3d(
            lo[0] - pad(0)..hi[0] + pad(0),
            -hi[2] - pad(2)..-lo[2] + pad(2),
            lo[1] - pad(1)..hi[1] + pad(1),
        )?;
    chart.with_projection(|mut p| {
        p.pitch = 0.5;
        p.yaw = 0.6;
        p.scale = 0.85;
        p.into_matrix()
    });
    chart.configure_axes().draw()?;
    let to3 = |v: &nalgebra::Vector3<f64>| (v.x, -v.z, v.y);
    chart.draw_series(LineSeries::new(
        recs.iter().map(|r| to3(&r.rho_r)),
        RED.stroke_width(2),
    ))?;
    chart.draw_series(LineSeries::new(
        recs.iter().map(|r| to3(&r.state.rho)),
        BLUE.stroke_width(2),
    ))?;
    root.present()?;
    Ok(())
}
