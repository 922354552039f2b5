//! The SVG of a run: the map (obstacles, people's tracks, the trolley, the return spot) with the
//! robot's trajectory coloured by stage, and the velocity commands over time below it, like the
//! paper's trajectory/velocity figure.

use std::fmt::Write;

use super::Simulation;

fn stage_colour(stage: &str) -> &'static str {
    match stage {
        "search" => "#999999",
        "approach" => "#1f77b4",
        "dock" => "#ff7f0e",
        "catch" => "#d62728",
        "back-off" => "#9467bd",
        "return" => "#2ca02c",
        "release" => "#17becf",
        _ => "#000000",
    }
}

/// The SVG text of `sim`'s run so far.
#[must_use]
pub fn svg(sim: &Simulation) -> String {
    let w = &sim.world;
    // bounds of everything drawn
    let mut xs: Vec<f64> = sim.log.iter().map(|e| e.pose[0]).collect();
    let mut ys: Vec<f64> = sim.log.iter().map(|e| e.pose[1]).collect();
    for r in &w.rects {
        for c in r.corners() {
            xs.push(c[0]);
            ys.push(c[1]);
        }
    }
    for d in &w.discs {
        xs.extend([d.centre[0] - d.radius, d.centre[0] + d.radius]);
        ys.extend([d.centre[1] - d.radius, d.centre[1] + d.radius]);
    }
    for p in sim.people_tracks.iter().flatten() {
        xs.push(p[0]);
        ys.push(p[1]);
    }
    xs.extend([w.trolley.x, w.return_spot.x]);
    ys.extend([w.trolley.y, w.return_spot.y]);
    let (x0, x1) = bounds(&xs);
    let (y0, y1) = bounds(&ys);
    let map_w = 800.0;
    let scale = map_w / (x1 - x0).max(1.0);
    let map_h = (y1 - y0).max(1.0) * scale;
    let plot_h = 220.0;
    let total_h = map_h + plot_h + 60.0;
    let px = |x: f64| (x - x0) * scale + 10.0;
    let py = |y: f64| (y1 - y) * scale + 10.0;
    let mut s = String::new();
    let _ = writeln!(
        s,
        r#"<svg xmlns="http://www.w3.org/2000/svg" width="{:.0}" height="{:.0}" font-family="sans-serif" font-size="12">"#,
        map_w + 20.0,
        total_h
    );
    let _ = writeln!(s, r#"<rect width="100%" height="100%" fill="white"/>"#);
    for r in &w.rects {
        let pts: Vec<String> = r
            .corners()
            .iter()
            .map(|c| format!("{:.1},{:.1}", px(c[0]), py(c[1])))
            .collect();
        let _ = writeln!(s, r##"<polygon points="{}" fill="#555"/>"##, pts.join(" "));
    }
    for d in &w.discs {
        let _ = writeln!(
            s,
            r##"<circle cx="{:.1}" cy="{:.1}" r="{:.1}" fill="#777"/>"##,
            px(d.centre[0]),
            py(d.centre[1]),
            d.radius * scale
        );
    }
    for track in &sim.people_tracks {
        let pts: Vec<String> = track
            .iter()
            .step_by(5)
            .map(|p| format!("{:.1},{:.1}", px(p[0]), py(p[1])))
            .collect();
        let _ = writeln!(
            s,
            r##"<polyline points="{}" fill="none" stroke="#e377c2" stroke-width="1" stroke-dasharray="3,3"/>"##,
            pts.join(" ")
        );
    }
    // the trajectory, one polyline per stage segment
    let mut k = 0;
    while k < sim.log.len() {
        let stage = sim.log[k].stage;
        let mut pts = Vec::new();
        let mut j = k;
        while j < sim.log.len() && sim.log[j].stage == stage {
            pts.push(format!(
                "{:.1},{:.1}",
                px(sim.log[j].pose[0]),
                py(sim.log[j].pose[1])
            ));
            j += 1;
        }
        if j < sim.log.len() {
            pts.push(format!(
                "{:.1},{:.1}",
                px(sim.log[j].pose[0]),
                py(sim.log[j].pose[1])
            ));
        }
        let _ = writeln!(
            s,
            r#"<polyline points="{}" fill="none" stroke="{}" stroke-width="2"/>"#,
            pts.join(" "),
            stage_colour(stage)
        );
        k = j;
    }
    let t = &w.trolley;
    let _ = writeln!(
        s,
        r##"<circle cx="{:.1}" cy="{:.1}" r="{:.1}" fill="none" stroke="#8c564b" stroke-width="2"/><line x1="{:.1}" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="#8c564b" stroke-width="2"/>"##,
        px(t.x),
        py(t.y),
        0.3 * scale,
        px(t.x),
        py(t.y),
        px(t.x + 0.45 * t.theta.cos()),
        py(t.y + 0.45 * t.theta.sin())
    );
    let r = &w.return_spot;
    let _ = writeln!(
        s,
        r##"<rect x="{:.1}" y="{:.1}" width="{:.1}" height="{:.1}" fill="none" stroke="#2ca02c" stroke-dasharray="4,2"/>"##,
        px(r.x) - 0.4 * scale,
        py(r.y) - 0.4 * scale,
        0.8 * scale,
        0.8 * scale
    );
    // legend
    let mut lx = 10.0;
    for stage in ["approach", "dock", "catch", "back-off", "return", "release"] {
        let _ = writeln!(
            s,
            r#"<rect x="{lx:.0}" y="{:.0}" width="12" height="12" fill="{}"/><text x="{:.0}" y="{:.0}">{stage}</text>"#,
            map_h + 22.0,
            stage_colour(stage),
            lx + 16.0,
            map_h + 32.0
        );
        lx += 95.0;
    }
    // velocity commands
    let top = map_h + 50.0;
    let t_end = sim.log.last().map_or(1.0, |e| e.t).max(1.0);
    let tx = |t: f64| 40.0 + t / t_end * (map_w - 40.0);
    let vy = |v: f64| top + plot_h * 0.5 - v * plot_h * 0.45;
    let _ = writeln!(
        s,
        r##"<line x1="40" y1="{:.1}" x2="{:.1}" y2="{:.1}" stroke="#ccc"/><text x="5" y="{:.1}">0</text><text x="5" y="{:.1}">1</text><text x="5" y="{:.1}">-1</text><text x="{:.1}" y="{:.1}">t = {t_end:.0} s</text>"##,
        vy(0.0),
        map_w,
        vy(0.0),
        vy(0.0) + 4.0,
        vy(1.0) + 4.0,
        vy(-1.0) + 4.0,
        map_w - 60.0,
        top + plot_h + 5.0
    );
    for (i, (name, colour)) in [("v (m/s)", "#1f77b4"), ("w (rad/s)", "#d62728")]
        .iter()
        .enumerate()
    {
        let pts: Vec<String> = sim
            .log
            .iter()
            .map(|e| format!("{:.1},{:.1}", tx(e.t), vy(e.cmd[i])))
            .collect();
        let _ = writeln!(
            s,
            r#"<polyline points="{}" fill="none" stroke="{colour}" stroke-width="1.2"/><text x="{:.0}" y="{:.0}" fill="{colour}">{name}</text>"#,
            pts.join(" "),
            60.0 + 90.0 * i as f64,
            top + 2.0
        );
    }
    s.push_str("</svg>\n");
    s
}

fn bounds(v: &[f64]) -> (f64, f64) {
    let lo = v.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = v.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if lo.is_finite() && hi.is_finite() {
        (lo - 0.5, hi + 0.5)
    } else {
        (0.0, 1.0)
    }
}
