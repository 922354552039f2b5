//! SVG box plot of the solve times per solver and start, one panel per stage, log scale.

use std::path::Path;

use plotters::prelude::*;

use crate::{CompareError, Mode, Record, Solver};

fn short(solver: Solver, mode: Mode) -> String {
    let s = match solver {
        Solver::Ours => "ours",
        Solver::OursClarabel => "ours+Clarabel",
        Solver::Ipopt => "IPOPT",
        Solver::Open => "OpEn",
        Solver::OursRti => "ours RTI",
    };
    format!("{s} {}", mode.label())
}

fn plot_err<E: std::fmt::Debug>(e: E) -> CompareError {
    CompareError::Plot(format!("{e:?}"))
}

/// Draws the box plot of `records` to the SVG file `path`.
pub fn box_plot(records: &[Record], path: &Path) -> Result<(), CompareError> {
    let mut stages: Vec<String> = records.iter().map(|r| r.stage.clone()).collect();
    stages.sort();
    stages.dedup();
    if stages.is_empty() {
        return Err(CompareError::Plot("no records".to_owned()));
    }
    let times_ms = records.iter().map(|r| r.solve_time_us / 1e3);
    let lo = times_ms.clone().fold(f64::INFINITY, f64::min).max(1e-4);
    let hi = times_ms.fold(0.0, f64::max).max(lo * 10.0);
    let lo = 10f64.powf(lo.log10().floor()) as f32;
    let hi = 10f64.powf(hi.log10().ceil()) as f32;
    let width = 520 * stages.len() as u32;
    let root = SVGBackend::new(path, (width, 560)).into_drawing_area();
    root.fill(&WHITE).map_err(plot_err)?;
    let panels = root.split_evenly((1, stages.len()));
    for (stage, area) in stages.iter().zip(panels.iter()) {
        let mut groups: Vec<(String, Quartiles)> = Vec::new();
        for solver in Solver::ALL {
            for mode in Mode::ALL {
                let t: Vec<f64> = records
                    .iter()
                    .filter(|r| &r.stage == stage && r.solver == solver && r.mode == mode)
                    .map(|r| r.solve_time_us / 1e3)
                    .collect();
                if !t.is_empty() {
                    groups.push((short(solver, mode), Quartiles::new(&t)));
                }
            }
        }
        let labels: Vec<String> = groups.iter().map(|(l, _)| l.clone()).collect();
        let mut chart = ChartBuilder::on(area)
            .caption(
                format!("{stage}: solve time per instance"),
                ("sans-serif", 18),
            )
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(labels[..].into_segmented(), (lo..hi).log_scale())
            .map_err(plot_err)?;
        chart
            .configure_mesh()
            .y_desc("solve time [ms] (log)")
            .x_label_style(("sans-serif", 12))
            .draw()
            .map_err(plot_err)?;
        let colors = [BLUE, RED, GREEN];
        chart
            .draw_series(groups.iter().enumerate().map(|(i, (label, q))| {
                Boxplot::new_vertical(SegmentValue::CenterOf(label), q)
                    .width(24)
                    .whisker_width(0.6)
                    .style(colors[(i / 2) % colors.len()])
            }))
            .map_err(plot_err)?;
    }
    root.present().map_err(plot_err)?;
    Ok(())
}
