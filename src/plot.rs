//! SVG plots rendered with plotters' SVG backend (no system fonts, no network): the UAV
//! trajectory, the convergence history, the per-slot secrecy against the secrecy capacity, the
//! sensing stream's power, a slot's beam pattern, and a sweep metric against the swept parameter.

use plotters::prelude::*;

use crate::model::{Point2, Scenario};
use crate::solver::{IterationRecord, SolveResult, Status};
use crate::sweep::SweepResult;

const SIZE: (u32, u32) = (960, 600);
/// Room right of the plot for the legend, so it never covers data.
const LEGEND_W: u32 = 190;
/// Ten pairwise distinct series colours (Okabe–Ito and four more); Fig. 2's eight series each get
/// their own.
const PALETTE: [RGBColor; 10] = [
    RGBColor(0, 114, 178),
    RGBColor(213, 94, 0),
    RGBColor(0, 158, 115),
    RGBColor(204, 121, 167),
    RGBColor(230, 159, 0),
    RGBColor(86, 180, 233),
    RGBColor(122, 81, 149),
    RGBColor(0, 0, 0),
    RGBColor(140, 86, 75),
    RGBColor(184, 134, 11),
];

/// The unit a field name carries (`_bps_hz`, `_dbm`, `_m`, ...), for axis titles.
pub fn unit_of(name: &str) -> &'static str {
    const SUFFIXES: [(&str, &str); 9] = [
        ("_bps_hz", "bps/Hz"),
        ("_dbm", "dBm"),
        ("_db", "dB"),
        ("_mps", "m/s"),
        ("_ms", "ms"),
        ("_wavelengths", "wavelengths"),
        ("_m", "m"),
        ("_s", "s"),
        ("iterations", "count"),
    ];
    SUFFIXES.iter().find(|(suffix, _)| name.ends_with(suffix)).map_or_else(
        || if name.ends_with("antennas") || name.ends_with("slots") || name.ends_with("devices") { "count" } else { "–" },
        |(_, unit)| unit,
    )
}

/// `name (unit)` for an axis title.
pub fn axis_title(name: &str) -> String {
    format!("{name} ({})", unit_of(name))
}

/// How a legend entry is drawn.
#[derive(Clone, Copy)]
enum Mark {
    Line,
    Triangle,
    Cross,
    Block,
    /// Text only (a note).
    Blank,
}

/// The legend in the column right of the plot (plotters' own series labels are clamped to the
/// plotting area, so they would cover the data).
fn draw_legend(root: &DrawingArea<SVGBackend<'_>, plotters::coord::Shift>, items: &[(String, RGBColor, Mark)]) -> Result<(), String> {
    let x = (SIZE.0 - LEGEND_W + 12) as i32;
    let (y0, row) = (50, 20);
    let h = row * items.len() as i32 + 10;
    root.draw(&Rectangle::new([(x, y0), (x + LEGEND_W as i32 - 24, y0 + h)], WHITE.filled())).map_err(err)?;
    root.draw(&Rectangle::new([(x, y0), (x + LEGEND_W as i32 - 24, y0 + h)], BLACK.stroke_width(1))).map_err(err)?;
    for (i, (label, color, mark)) in items.iter().enumerate() {
        let y = y0 + 15 + row * i as i32;
        let (sx, color) = (x + 8, *color);
        match mark {
            Mark::Line => root.draw(&PathElement::new(vec![(sx, y), (sx + 22, y)], color.stroke_width(2))),
            Mark::Triangle => root.draw(&TriangleMarker::new((sx + 11, y), 6, color.filled())),
            Mark::Cross => root.draw(&Cross::new((sx + 11, y), 6, color.stroke_width(2))),
            Mark::Block => root.draw(&Rectangle::new([(sx, y - 5), (sx + 22, y + 5)], color.filled())),
            Mark::Blank => Ok(()),
        }
        .map_err(err)?;
        root.draw(&Text::new(label.clone(), (sx + 30, y - 7), ("sans-serif", 14))).map_err(err)?;
    }
    Ok(())
}

/// Decimals that make every tick label over `lo..hi` distinct (about ten ticks), and the pixel
/// width of the label area that holds them and the axis title without overlap.
fn tick_format(lo: f64, hi: f64) -> (usize, u32) {
    let step = ((hi - lo).abs() / 10.0).max(1e-12);
    let decimals = (-step.log10()).ceil().clamp(0.0, 12.0) as usize;
    let widest = [lo, hi].iter().map(|v| format!("{v:.decimals$}").len()).max().unwrap_or(4) as u32;
    (decimals, 34 + 8 * widest)
}

/// Metrics a sweep plot can show.
pub const SWEEP_METRICS: [&str; 8] = [
    "objective_bps_hz",
    "avg_secrecy_rate_bps_hz",
    "avg_secrecy_capacity_bps_hz",
    "min_device_secrecy_rate_bps_hz",
    "min_sensing_rate_bps_hz",
    "upper_bound_bps_hz",
    "iterations",
    "solve_ms",
];

fn err<E: std::fmt::Debug>(e: E) -> String {
    format!("plot: {e:?}")
}

fn padded(lo: f64, hi: f64) -> (f64, f64) {
    // A flat series still gets a readable span (relative 1e-6 of its level at least).
    let span = (hi - lo).abs().max(1e-6 * lo.abs().max(hi.abs())).max(1e-9);
    (lo - 0.05 * span, hi + 0.05 * span)
}

/// UAV paths (one per labelled result) with device, target, start, end and slot markers.
pub fn trajectory_svg(scenario: &Scenario, paths: &[(&str, &SolveResult)], title: &str) -> Result<String, String> {
    let s_count = scenario.time.slots;
    let devices: Vec<Vec<Point2>> =
        scenario.device_nodes().iter().map(|(node, _)| (0..s_count).map(|s| node.at(s)).collect()).collect();
    let device: Vec<Point2> = devices.iter().flatten().copied().collect();
    let target: Vec<Point2> = (0..s_count).map(|s| scenario.target.at(s)).collect();
    let mut all: Vec<Point2> = vec![scenario.uav.start_m, scenario.uav.end_m];
    all.extend(&device);
    all.extend(&target);
    for (_, r) in paths {
        all.extend(&r.trajectory_m);
    }
    let (x0, x1) = padded(all.iter().map(|p| p[0]).fold(f64::INFINITY, f64::min), all.iter().map(|p| p[0]).fold(f64::NEG_INFINITY, f64::max));
    let (y0, y1) = padded(all.iter().map(|p| p[1]).fold(f64::INFINITY, f64::min), all.iter().map(|p| p[1]).fold(f64::NEG_INFINITY, f64::max));
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, SIZE).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let (ydec, ywidth) = tick_format(y0, y1);
        let (xdec, _) = tick_format(x0, x1);
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 20))
            .margin(15)
            .margin_right(LEGEND_W)
            .x_label_area_size(44)
            .y_label_area_size(ywidth)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("x (m)")
            .y_desc("y (m)")
            .x_label_formatter(&|v| format!("{v:.xdec$}"))
            .y_label_formatter(&|v| format!("{v:.ydec$}"))
            .draw()
            .map_err(err)?;
        for (i, (label, r)) in paths.iter().enumerate() {
            let color = PALETTE[i % PALETTE.len()];
            let pts: Vec<(f64, f64)> = r.trajectory_m.iter().map(|p| (p[0], p[1])).collect();
            // The path flies on from the last slot to the end point: draw that leg too.
            let mut line = pts.clone();
            line.push((scenario.uav.end_m[0], scenario.uav.end_m[1]));
            chart
                .draw_series(LineSeries::new(line, color.stroke_width(2)))
                .map_err(err)?
                .label(label.to_string())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
            chart.draw_series(pts.iter().map(|&p| Circle::new(p, 2, color.filled()))).map_err(err)?;
        }
        let marker = |chart: &mut ChartContext<'_, _, _>, pts: Vec<(f64, f64)>, color: RGBColor, label: &str| -> Result<(), String> {
            chart
                .draw_series(pts.into_iter().map(|p| TriangleMarker::new(p, 7, color.filled())))
                .map_err(err)?
                .label(label.to_string())
                .legend(move |(x, y)| TriangleMarker::new((x + 10, y), 6, color.filled()));
            Ok(())
        };
        let device_label = if devices.len() > 1 { "devices" } else { "device" };
        marker(&mut chart, device.iter().map(|p| (p[0], p[1])).collect(), RGBColor(0, 128, 0), device_label)?;
        if devices.len() > 1 {
            // Each device is named where it starts, as the schedule plot and the JSON number it.
            chart
                .draw_series(devices.iter().enumerate().map(|(k, track)| {
                    Text::new(format!("d{}", k + 1), (track[0][0], track[0][1]), ("sans-serif", 14).into_font().color(&RGBColor(0, 100, 0)))
                }))
                .map_err(err)?;
        }
        marker(&mut chart, target.iter().map(|p| (p[0], p[1])).collect(), RGBColor(200, 0, 0), "target (Eve)")?;
        chart
            .draw_series([Cross::new((scenario.uav.start_m[0], scenario.uav.start_m[1]), 7, BLACK.stroke_width(2))])
            .map_err(err)?
            .label("start")
            .legend(|(x, y)| Cross::new((x + 10, y), 6, BLACK.stroke_width(2)));
        chart
            .draw_series([Cross::new((scenario.uav.end_m[0], scenario.uav.end_m[1]), 7, RGBColor(120, 120, 120).stroke_width(2))])
            .map_err(err)?
            .label("end")
            .legend(|(x, y)| Cross::new((x + 10, y), 6, RGBColor(120, 120, 120).stroke_width(2)));
        let mut items: Vec<(String, RGBColor, Mark)> =
            paths.iter().enumerate().map(|(i, (l, _))| (l.to_string(), PALETTE[i % PALETTE.len()], Mark::Line)).collect();
        items.push((device_label.into(), RGBColor(0, 128, 0), Mark::Triangle));
        items.push(("target (Eve)".into(), RGBColor(200, 0, 0), Mark::Triangle));
        items.push(("start".into(), BLACK, Mark::Cross));
        items.push(("end".into(), RGBColor(120, 120, 120), Mark::Cross));
        draw_legend(&root, &items)?;
        root.present().map_err(err)?;
    }
    Ok(svg)
}

/// The TDMA schedule of a multi-device result (MODEL.md §8): per slot, the fractions of the
/// devices stacked from 0 to 1, one colour per device (`d1` is `devices[0]`).
pub fn schedule_svg(r: &SolveResult, title: &str) -> Result<String, String> {
    let schedule = r.schedule.as_ref().ok_or("the result has no schedule (it is a one-device result)")?;
    let k_count = schedule.first().map_or(0, Vec::len);
    let slots = schedule.len();
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, SIZE).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 20))
            .margin(15)
            .margin_right(LEGEND_W)
            .x_label_area_size(44)
            .y_label_area_size(54)
            .build_cartesian_2d(0.5..(slots as f64 + 0.5), 0.0..1.0)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc("slot (index)")
            .y_desc("fraction of the slot (share)")
            .x_label_formatter(&|v| if (v - v.round()).abs() < 1e-9 { format!("{v:.0}") } else { String::new() })
            .y_label_formatter(&|v| format!("{v:.1}"))
            .draw()
            .map_err(err)?;
        for k in 0..k_count {
            let color = PALETTE[k % PALETTE.len()];
            chart
                .draw_series(schedule.iter().enumerate().filter(|(_, row)| row[k] > 0.0).map(|(s, row)| {
                    let below: f64 = row[..k].iter().sum();
                    let x = s as f64 + 1.0;
                    Rectangle::new([(x - 0.45, below), (x + 0.45, (below + row[k]).min(1.0))], color.filled())
                }))
                .map_err(err)?;
        }
        let items: Vec<(String, RGBColor, Mark)> =
            (0..k_count).map(|k| (format!("d{}", k + 1), PALETTE[k % PALETTE.len()], Mark::Block)).collect();
        draw_legend(&root, &items)?;
        root.present().map_err(err)?;
    }
    Ok(svg)
}

/// Objective against outer iteration, one line per labelled history.
pub fn convergence_svg(series: &[(&str, &[IterationRecord])], title: &str) -> Result<String, String> {
    let points: Vec<&IterationRecord> = series.iter().flat_map(|(_, h)| h.iter()).collect();
    let x1 = points.iter().map(|r| r.iteration).max().unwrap_or(1).max(1) as f64;
    let (y0, y1) = padded(
        points.iter().map(|r| r.objective_bps_hz).fold(f64::INFINITY, f64::min).min(f64::MAX),
        points.iter().map(|r| r.objective_bps_hz).fold(f64::NEG_INFINITY, f64::max).max(f64::MIN),
    );
    let (y0, y1) = if points.is_empty() { (0.0, 1.0) } else { (y0, y1) };
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, SIZE).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let (ydec, ywidth) = tick_format(y0, y1);
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 20))
            .margin(15)
            .margin_right(LEGEND_W)
            .x_label_area_size(44)
            .y_label_area_size(ywidth)
            .build_cartesian_2d(0.0..x1, y0..y1)
            .map_err(err)?;
        // Iterations are whole numbers: label only the integer ticks, without a decimal point.
        let x_labels = (x1 as usize + 1).min(11);
        chart
            .configure_mesh()
            .x_desc("outer iteration (count)")
            .y_desc("objective (bps/Hz)")
            .x_labels(x_labels)
            .x_label_formatter(&|v| if (v - v.round()).abs() < 1e-9 { format!("{v:.0}") } else { String::new() })
            .y_label_formatter(&|v| format!("{v:.ydec$}"))
            .draw()
            .map_err(err)?;
        for (i, (label, history)) in series.iter().enumerate() {
            let color = PALETTE[i % PALETTE.len()];
            let pts: Vec<(f64, f64)> = history.iter().map(|r| (r.iteration as f64, r.objective_bps_hz)).collect();
            chart
                .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))
                .map_err(err)?
                .label(label.to_string())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
            chart.draw_series(pts.iter().map(|&p| Circle::new(p, 3, color.filled()))).map_err(err)?;
        }
        let items: Vec<(String, RGBColor, Mark)> =
            series.iter().enumerate().map(|(i, (l, _))| (l.to_string(), PALETTE[i % PALETTE.len()], Mark::Line)).collect();
        draw_legend(&root, &items)?;
        root.present().map_err(err)?;
    }
    Ok(svg)
}

/// Lines `y(x)` with markers, one per series (`x_desc`/`y_desc` carry the units).
pub fn lines_svg(series: &[(&str, Vec<(f64, f64)>)], title: &str, x_desc: &str, y_desc: &str) -> Result<String, String> {
    let pts: Vec<(f64, f64)> = series.iter().flat_map(|(_, p)| p.iter().copied()).filter(|p| p.0.is_finite() && p.1.is_finite()).collect();
    if pts.is_empty() {
        return Err(format!("{title}: nothing to plot"));
    }
    let (x0, x1) = padded(pts.iter().map(|p| p.0).fold(f64::INFINITY, f64::min), pts.iter().map(|p| p.0).fold(f64::NEG_INFINITY, f64::max));
    let (y0, y1) = padded(pts.iter().map(|p| p.1).fold(f64::INFINITY, f64::min), pts.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max));
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, SIZE).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let (xdec, _) = tick_format(x0, x1);
        let (ydec, ywidth) = tick_format(y0, y1);
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 20))
            .margin(15)
            .margin_right(LEGEND_W)
            .x_label_area_size(44)
            .y_label_area_size(ywidth)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(err)?;
        chart
            .configure_mesh()
            .x_desc(x_desc)
            .y_desc(y_desc)
            .x_label_formatter(&|v| format!("{v:.xdec$}"))
            .y_label_formatter(&|v| format!("{v:.ydec$}"))
            .draw()
            .map_err(err)?;
        for (i, (label, line)) in series.iter().enumerate() {
            let color = PALETTE[i % PALETTE.len()];
            chart
                .draw_series(LineSeries::new(line.clone(), color.stroke_width(2)))
                .map_err(err)?
                .label(label.to_string())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
            chart.draw_series(line.iter().map(|&p| Circle::new(p, 3, color.filled()))).map_err(err)?;
        }
        let items: Vec<(String, RGBColor, Mark)> =
            series.iter().enumerate().map(|(i, (l, _))| (l.to_string(), PALETTE[i % PALETTE.len()], Mark::Line)).collect();
        draw_legend(&root, &items)?;
        root.present().map_err(err)?;
    }
    Ok(svg)
}

/// The x coordinate of a swept value: a number, or 0/1 for `false`/`true`.
fn x_of(v: &serde_json::Value) -> Option<f64> {
    v.as_f64().or_else(|| v.as_bool().map(|b| if b { 1.0 } else { 0.0 }))
}

/// Whether a sweep's values give an x axis: all numbers, or all booleans.
pub fn plottable_values(result: &SweepResult) -> bool {
    result.points.iter().all(|p| p.value.is_number()) || result.points.iter().all(|p| p.value.is_boolean())
}

/// A sweep metric against the (numeric or boolean) swept parameter, one line per algorithm. Values where
/// every algorithm is infeasible are shaded; infeasible points are drawn as crosses on zero.
/// Monte Carlo points (`realizations > 1`) carry error bars: the 95% confidence interval of the
/// mean over the channel draws.
pub fn sweep_svg(result: &SweepResult, metric: &str) -> Result<String, String> {
    if !SWEEP_METRICS.contains(&metric) {
        return Err(format!("unknown metric `{metric}`; one of {}", SWEEP_METRICS.join(", ")));
    }
    let value_of = |p: &crate::sweep::SweepPoint| -> Option<f64> {
        match metric {
            "objective_bps_hz" => Some(p.objective_bps_hz),
            "min_device_secrecy_rate_bps_hz" => p.min_device_secrecy_rate_bps_hz,
            "avg_secrecy_rate_bps_hz" => Some(p.avg_secrecy_rate_bps_hz),
            "avg_secrecy_capacity_bps_hz" => p.avg_secrecy_capacity_bps_hz,
            "min_sensing_rate_bps_hz" => Some(p.min_sensing_rate_bps_hz),
            "upper_bound_bps_hz" => p.upper_bound_bps_hz,
            "iterations" => Some(p.iterations as f64),
            _ => Some(p.solve_ms),
        }
    };
    // Monte Carlo points: the 95% confidence interval of the mean, drawn as an error bar.
    let interval_of = |p: &crate::sweep::SweepPoint| -> Option<f64> {
        let st = p.statistics.as_ref()?;
        let m = match metric {
            "objective_bps_hz" => &st.objective_bps_hz,
            "min_device_secrecy_rate_bps_hz" => st.min_device_secrecy_rate_bps_hz.as_ref()?,
            "avg_secrecy_rate_bps_hz" => &st.avg_secrecy_rate_bps_hz,
            "avg_secrecy_capacity_bps_hz" => st.avg_secrecy_capacity_bps_hz.as_ref()?,
            "min_sensing_rate_bps_hz" => &st.min_sensing_rate_bps_hz,
            "upper_bound_bps_hz" => st.upper_bound_bps_hz.as_ref()?,
            "iterations" => &st.iterations,
            _ => &st.solve_ms,
        };
        m.ci95.filter(|c| c.is_finite())
    };
    let xs: Vec<f64> = result.points.iter().filter_map(|p| x_of(&p.value)).collect();
    if !plottable_values(result) || xs.is_empty() {
        return Err(format!("parameter `{}` has non-numeric values; only numeric and boolean sweeps can be plotted", result.parameter));
    }
    // A boolean parameter (`uav.sensing_stream`) sits at 0 and 1, labelled false and true.
    let boolean_x = result.points.iter().all(|p| p.value.is_boolean());
    let (x0, x1) = if boolean_x {
        (-0.5, 1.5)
    } else {
        padded(xs.iter().copied().fold(f64::INFINITY, f64::min), xs.iter().copied().fold(f64::NEG_INFINITY, f64::max))
    };
    let ys: Vec<f64> = result
        .points
        .iter()
        .filter_map(|p| value_of(p).map(|v| (v, interval_of(p).unwrap_or(0.0))))
        .flat_map(|(v, c)| [v - c, v + c])
        .filter(|v| v.is_finite())
        .collect();
    let (y0, y1) = if ys.is_empty() { (0.0, 1.0) } else { padded(ys.iter().copied().fold(0.0, f64::min), ys.iter().copied().fold(f64::NEG_INFINITY, f64::max)) };
    let mut algorithms: Vec<crate::model::Algorithm> = Vec::new();
    for p in &result.points {
        if !algorithms.contains(&p.algorithm) {
            algorithms.push(p.algorithm);
        }
    }
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, SIZE).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let (ydec, ywidth) = tick_format(y0, y1);
        let (xdec, _) = tick_format(x0, x1);
        let mut chart = ChartBuilder::on(&root)
            .caption(format!("{metric} vs {}", result.parameter), ("sans-serif", 20))
            .margin(15)
            .margin_right(LEGEND_W)
            .x_label_area_size(44)
            .y_label_area_size(ywidth)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(err)?;
        // Integer parameters (slots, antennas, devices) get integer ticks only.
        let integer_x = xs.iter().all(|x| x.fract() == 0.0);
        let x_ticks = if boolean_x { 5 } else if integer_x { ((x1 - x0).floor() as usize + 1).clamp(2, 11) } else { 10 };
        chart
            .configure_mesh()
            .x_desc(axis_title(&result.parameter))
            .y_desc(axis_title(metric))
            .x_labels(x_ticks)
            .x_label_formatter(&|v| {
                if boolean_x {
                    if v.abs() < 1e-9 {
                        "false".into()
                    } else if (v - 1.0).abs() < 1e-9 {
                        "true".into()
                    } else {
                        String::new()
                    }
                } else if !integer_x {
                    format!("{v:.xdec$}")
                } else if (v - v.round()).abs() < 1e-9 {
                    format!("{v:.0}")
                } else {
                    String::new()
                }
            })
            .y_label_formatter(&|v| format!("{v:.ydec$}"))
            .draw()
            .map_err(err)?;
        if ys.is_empty() {
            // e.g. `upper_bound_bps_hz` of a sweep run without the bound: say so, not empty axes.
            let note = format!("no data: no point has a value for {metric}");
            chart.plotting_area().draw(&Text::new(note, (x0 + 0.05 * (x1 - x0), 0.5), ("sans-serif", 18))).map_err(err)?;
        }
        // Shade values where no algorithm is feasible.
        let mut distinct: Vec<f64> = xs.clone();
        distinct.sort_by(f64::total_cmp);
        distinct.dedup();
        let step = distinct.windows(2).map(|w| w[1] - w[0]).fold(f64::INFINITY, f64::min);
        let half = if step.is_finite() { 0.5 * step } else { 0.05 * (x1 - x0) };
        let infeasible: Vec<f64> = distinct
            .iter()
            .copied()
            .filter(|&x| result.points.iter().filter(|p| x_of(&p.value) == Some(x)).all(|p| p.status == Status::Infeasible))
            .collect();
        if !infeasible.is_empty() {
            let shade = RGBColor(220, 220, 220);
            chart
                .draw_series(infeasible.iter().map(|&x| Rectangle::new([(x - half, y0), (x + half, y1)], shade.filled())))
                .map_err(err)?
                .label("infeasible")
                .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 20, y + 5)], shade.filled()));
        }
        for (i, alg) in algorithms.iter().enumerate() {
            let color = PALETTE[i % PALETTE.len()];
            let mut pts: Vec<(f64, f64, bool)> = result
                .points
                .iter()
                .filter(|p| p.algorithm == *alg)
                .filter_map(|p| Some((x_of(&p.value)?, value_of(p)?, p.status == Status::Infeasible)))
                .collect();
            pts.sort_by(|a, b| a.0.total_cmp(&b.0));
            let feasible: Vec<(f64, f64)> = pts.iter().filter(|p| !p.2).map(|p| (p.0, p.1)).collect();
            chart
                .draw_series(LineSeries::new(feasible.clone(), color.stroke_width(2)))
                .map_err(err)?
                .label(alg.as_str())
                .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], color.stroke_width(2)));
            chart.draw_series(feasible.iter().map(|&p| Circle::new(p, 3, color.filled()))).map_err(err)?;
            let bars: Vec<(f64, f64, f64)> = result
                .points
                .iter()
                .filter(|p| p.algorithm == *alg && p.status != Status::Infeasible)
                .filter_map(|p| Some((x_of(&p.value)?, value_of(p)?, interval_of(p)?)))
                .collect();
            // Bar with caps a fiftieth of the x range wide (plotters' ErrorBar needs a feature).
            let cap = 0.01 * (x1 - x0);
            chart
                .draw_series(bars.iter().flat_map(|&(x, y, c)| {
                    [
                        PathElement::new(vec![(x, y - c), (x, y + c)], color.stroke_width(1)),
                        PathElement::new(vec![(x - cap, y - c), (x + cap, y - c)], color.stroke_width(1)),
                        PathElement::new(vec![(x - cap, y + c), (x + cap, y + c)], color.stroke_width(1)),
                    ]
                }))
                .map_err(err)?;
            chart
                .draw_series(pts.iter().filter(|p| p.2).map(|p| Cross::new((p.0, 0.0), 5, color.stroke_width(2))))
                .map_err(err)?;
        }
        let mut items: Vec<(String, RGBColor, Mark)> = Vec::new();
        if !infeasible.is_empty() {
            items.push(("infeasible".into(), RGBColor(220, 220, 220), Mark::Block));
        }
        items.extend(algorithms.iter().enumerate().map(|(i, a)| (a.as_str().to_string(), PALETTE[i % PALETTE.len()], Mark::Line)));
        draw_legend(&root, &items)?;
        root.present().map_err(err)?;
    }
    Ok(svg)
}

/// One line of [`series_svg`]: `None` entries are gaps (the line breaks there).
struct Line {
    label: String,
    color: RGBColor,
    points: Vec<Option<(f64, f64)>>,
    /// Circles on the points (off for dense curves such as a beam pattern).
    markers: bool,
    /// Stroke width: reference lines are wider, so that a series on top of them still shows them.
    width: u32,
}

/// A vertical marker line of [`series_svg`] (a direction in the beam pattern).
struct Marker {
    label: String,
    color: RGBColor,
    x: f64,
}

/// The runs of consecutive `Some` points.
fn runs(points: &[Option<(f64, f64)>]) -> Vec<Vec<(f64, f64)>> {
    let mut out: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut cur = Vec::new();
    for p in points {
        match p {
            Some(p) if p.0.is_finite() && p.1.is_finite() => cur.push(*p),
            _ => {
                if !cur.is_empty() {
                    out.push(std::mem::take(&mut cur));
                }
            }
        }
    }
    if !cur.is_empty() {
        out.push(cur);
    }
    out
}

/// Lines with gaps, vertical markers and crosses on the bottom edge (`crosses`: x positions and
/// their legend label), the legend right of the plot. `x_range` fixes the x axis; `whole_x`
/// labels only integer ticks (slot indices).
#[allow(clippy::too_many_arguments)]
fn series_svg(
    title: &str,
    x_desc: &str,
    y_desc: &str,
    x_range: Option<(f64, f64)>,
    whole_x: bool,
    lines: &[Line],
    markers: &[Marker],
    crosses: Option<(&str, RGBColor, &[f64])>,
    notes: &[String],
) -> Result<String, String> {
    let pts: Vec<(f64, f64)> = lines.iter().flat_map(|l| runs(&l.points)).flatten().collect();
    if pts.is_empty() {
        return Err(format!("{title}: nothing to plot"));
    }
    let (x0, x1) = x_range.unwrap_or_else(|| {
        padded(pts.iter().map(|p| p.0).fold(f64::INFINITY, f64::min), pts.iter().map(|p| p.0).fold(f64::NEG_INFINITY, f64::max))
    });
    let (y0, y1) = padded(pts.iter().map(|p| p.1).fold(f64::INFINITY, f64::min), pts.iter().map(|p| p.1).fold(f64::NEG_INFINITY, f64::max));
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, SIZE).into_drawing_area();
        root.fill(&WHITE).map_err(err)?;
        let (xdec, _) = tick_format(x0, x1);
        let (ydec, ywidth) = tick_format(y0, y1);
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 20))
            .margin(15)
            .margin_right(LEGEND_W)
            .x_label_area_size(44)
            .y_label_area_size(ywidth)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(err)?;
        let x_ticks = if whole_x { ((x1 - x0).floor() as usize + 1).clamp(2, 11) } else { 10 };
        chart
            .configure_mesh()
            .x_desc(x_desc)
            .y_desc(y_desc)
            .x_labels(x_ticks)
            .x_label_formatter(&|v| {
                if !whole_x {
                    format!("{v:.xdec$}")
                } else if (v - v.round()).abs() < 1e-9 {
                    format!("{v:.0}")
                } else {
                    String::new()
                }
            })
            .y_label_formatter(&|v| format!("{v:.ydec$}"))
            .draw()
            .map_err(err)?;
        for m in markers {
            let color = m.color;
            chart.draw_series([PathElement::new(vec![(m.x, y0), (m.x, y1)], color.stroke_width(2))]).map_err(err)?;
        }
        // The first-listed series on top.
        for l in lines.iter().rev() {
            let color = l.color;
            for run in runs(&l.points) {
                chart.draw_series(LineSeries::new(run.clone(), color.stroke_width(l.width))).map_err(err)?;
                if l.markers {
                    chart.draw_series(run.iter().map(|&p| Circle::new(p, 3, color.filled()))).map_err(err)?;
                }
            }
        }
        if let Some((_, color, xs)) = crosses {
            chart.draw_series(xs.iter().map(|&x| Cross::new((x, y0), 5, color.stroke_width(2)))).map_err(err)?;
        }
        let mut items: Vec<(String, RGBColor, Mark)> = lines.iter().map(|l| (l.label.clone(), l.color, Mark::Line)).collect();
        items.extend(markers.iter().map(|m| (m.label.clone(), m.color, Mark::Line)));
        if let Some((label, color, xs)) = crosses {
            if !xs.is_empty() {
                items.push((label.to_string(), color, Mark::Cross));
            }
        }
        items.extend(notes.iter().map(|n| (n.clone(), BLACK, Mark::Blank)));
        draw_legend(&root, &items)?;
        root.present().map_err(err)?;
    }
    Ok(svg)
}

/// Slot indices 1..=S as x coordinates.
fn slot_points(values: &[f64]) -> Vec<Option<(f64, f64)>> {
    values.iter().enumerate().map(|(s, &v)| Some((s as f64 + 1.0, v))).collect()
}

fn slot_range(slots: usize) -> (f64, f64) {
    (0.5, slots.max(1) as f64 + 0.5)
}

/// A device's secrecy rate during its own sub-slot, `[log2(1+γ_d) − log2(1+γ_e)]⁺` (the
/// result's per-device `secrecy_rate_bps_hz` is that times the slot fraction).
fn sub_slot_secrecy(per_slot: &crate::solver::metrics::PerSlot) -> Vec<f64> {
    match (&per_slot.device_rate_bps_hz, &per_slot.eve_rate_bps_hz) {
        (Some(d), Some(e)) => d.iter().zip(e).map(|(d, e)| (d - e).max(0.0)).collect(),
        _ => per_slot.secrecy_rate_bps_hz.clone(),
    }
}

/// Per slot, the secrecy rate against the secrecy capacity at the same position (MODEL.md fact
/// 12: no transmission from there keeps more secret). With several devices one pair of lines
/// per device, each over its own sub-slot (the rate while that device is served, and its
/// capacity). A result without `secrecy_capacity_bps_hz` (from before it existed) shows the
/// rates alone.
pub fn per_slot_secrecy_svg(r: &SolveResult, title: &str) -> Result<String, String> {
    let slots = r.trajectory_m.len();
    let mut lines = Vec::new();
    let mut notes = Vec::new();
    match &r.metrics.per_device {
        None => {
            let ps = &r.metrics.per_slot;
            lines.push(Line { label: "secrecy rate".into(), color: PALETTE[0], points: slot_points(&ps.secrecy_rate_bps_hz), markers: true, width: 2 });
            match &ps.secrecy_capacity_bps_hz {
                Some(c) => lines.push(Line { label: "secrecy capacity".into(), color: PALETTE[1], points: slot_points(c), markers: false, width: 5 }),
                None => notes.push("(no capacity in result)".into()),
            }
        }
        Some(devices) => {
            for (k, d) in devices.iter().enumerate() {
                let (rate, cap) = (PALETTE[(2 * k) % PALETTE.len()], PALETTE[(2 * k + 1) % PALETTE.len()]);
                lines.push(Line { label: format!("d{} rate", k + 1), color: rate, points: slot_points(&sub_slot_secrecy(&d.per_slot)), markers: true, width: 2 });
                if let Some(c) = &d.per_slot.secrecy_capacity_bps_hz {
                    lines.push(Line { label: format!("d{} capacity", k + 1), color: cap, points: slot_points(c), markers: false, width: 5 });
                }
            }
            notes.push("rates: own sub-slot".into());
        }
    }
    series_svg(title, "slot (index)", "secrecy (bps/Hz)", Some(slot_range(slots)), true, &lines, &[], None, &notes)
}

/// Whether the result carries the sensing stream's per-slot power (MODEL.md §10).
pub fn has_sensing_stream(r: &SolveResult) -> bool {
    r.metrics.per_slot.sensing_stream_power_dbm.is_some()
        || r.metrics.per_device.as_ref().is_some_and(|d| d.iter().any(|d| d.per_slot.sensing_stream_power_dbm.is_some()))
}

/// Per slot, the sensing stream's power `tr R` beside the total transmit power `||w||² + tr R`
/// (MODEL.md §10); slots where `R = 0` are crosses on the bottom edge. With several devices
/// one pair per device (its sub-slot's transmission).
pub fn stream_power_svg(r: &SolveResult, title: &str) -> Result<String, String> {
    if !has_sensing_stream(r) {
        return Err("the result has no sensing stream (uav.sensing_stream was false)".into());
    }
    let slots = r.trajectory_m.len();
    let pairs: Vec<(String, &crate::solver::metrics::PerSlot)> = match &r.metrics.per_device {
        None => vec![(String::new(), &r.metrics.per_slot)],
        Some(devices) => devices.iter().enumerate().map(|(k, d)| (format!("d{} ", k + 1), &d.per_slot)).collect(),
    };
    let mut lines = Vec::new();
    let mut zero = Vec::new();
    for (k, (prefix, ps)) in pairs.iter().enumerate() {
        let (total_c, stream_c) = (PALETTE[(2 * k) % PALETTE.len()], PALETTE[(2 * k + 1) % PALETTE.len()]);
        if let Some(total) = &ps.tx_power_dbm {
            lines.push(Line { label: format!("{prefix}total tx power"), color: total_c, points: slot_points(total), markers: true, width: 2 });
        }
        let stream = ps.sensing_stream_power_dbm.clone().unwrap_or_default();
        zero.extend(stream.iter().enumerate().filter(|(_, p)| p.is_none()).map(|(s, _)| s as f64 + 1.0));
        let points = stream.iter().enumerate().map(|(s, p)| p.map(|p| (s as f64 + 1.0, p))).collect();
        lines.push(Line { label: format!("{prefix}stream power"), color: stream_c, points, markers: true, width: 2 });
    }
    zero.sort_by(f64::total_cmp);
    zero.dedup();
    series_svg(title, "slot (index)", "power (dBm)", Some(slot_range(slots)), true, &lines, &[], Some(("no stream (R = 0)", RGBColor(120, 120, 120), &zero)), &[])
}

/// Angles of the beam pattern: 0..180° in 0.25° steps (721), finer for large arrays.
pub fn pattern_angles(tx_antennas: usize) -> usize {
    721.max(32 * tx_antennas + 1)
}

/// `|a(c)ᴴv|²` for `a_N(c)_n = exp(j·2π·δ·n·c)` (MODEL.md §1) and `v` as `[re, im]` pairs.
fn array_gain(v: &[[f64; 2]], spacing: f64, c: f64) -> f64 {
    let (mut re, mut im) = (0.0, 0.0);
    for (n, z) in v.iter().enumerate() {
        // conj(a_n)·v_n with a_n = e^{jφn}: (cos φn − j sin φn)(x + jy).
        let (sin, cos) = (2.0 * std::f64::consts::PI * spacing * n as f64 * c).sin_cos();
        re += cos * z[0] + sin * z[1];
        im += cos * z[1] - sin * z[0];
    }
    re * re + im * im
}

/// The direction of `node` seen from the UAV at `q`: θ in degrees, `cos θ` the direction cosine
/// w.r.t. the array (x) axis of MODEL.md §1.
fn direction_deg(q: Point2, node: Point2, altitude_m: f64) -> f64 {
    let (_, c) = crate::channel::geometry(q, node, altitude_m);
    c.clamp(-1.0, 1.0).acos().to_degrees()
}

/// The beam pattern of slot `slot` (1-based): the information beam's `|a(θ)ᴴw|²` and, with the
/// sensing stream, `Σ_i |a(θ)ᴴr_i|² = a(θ)ᴴRa(θ)`, over θ = 0..180° (`c = cos θ`, the array
/// along x), in dBm (power × array gain, floored 60 dB under the peak), with the directions of
/// the device(s), the target and any eavesdroppers from the UAV's position in that slot. With
/// several devices each sub-slot's beam and stream.
pub fn beam_pattern_svg(scenario: &Scenario, r: &SolveResult, slot: usize, title: &str) -> Result<String, String> {
    let slots = r.trajectory_m.len();
    if r.transmit_beamformers.len() != slots || slots == 0 {
        return Err("the result has no beams (infeasible?)".into());
    }
    if !(1..=slots).contains(&slot) {
        return Err(format!("slot {slot} does not exist: the result has slots 1..={slots}"));
    }
    let s = slot - 1;
    let q = r.trajectory_m[s];
    let (n_tx, spacing, h) = (scenario.uav.tx_antennas, scenario.uav.antenna_spacing_wavelengths, r.altitude_m);
    let k_count = match &r.transmit_beamformers {
        crate::solver::TransmitBeamformers::PerSlot(_) => 1,
        crate::solver::TransmitBeamformers::PerSubSlot(b) => b[s].len(),
    };
    if r.transmit_beamformers.beam(s, 0).len() != n_tx {
        return Err(format!("the beams have {} antennas, the scenario {n_tx}: not the scenario of this result", r.transmit_beamformers.beam(s, 0).len()));
    }
    let streams = |k: usize| -> Option<&Vec<Vec<[f64; 2]>>> {
        match r.sensing_streams.as_ref()? {
            crate::solver::SensingStreams::PerSlot(v) => v.get(s),
            crate::solver::SensingStreams::PerSubSlot(v) => v.get(s)?.get(k),
        }
    };
    let n = pattern_angles(n_tx);
    let angles: Vec<f64> = (0..n).map(|i| 180.0 * i as f64 / (n - 1) as f64).collect();
    let dbm = |p: f64| 10.0 * (p * 1e3).max(1e-300).log10();
    let mut curves: Vec<(String, Vec<f64>)> = Vec::new();
    let mut notes = Vec::new();
    for k in 0..k_count {
        let (w_label, r_label) = if k_count == 1 {
            ("info beam w".to_string(), "stream R".to_string())
        } else {
            let a = r.schedule.as_ref().and_then(|sch| sch.get(s)).and_then(|row| row.get(k)).copied().unwrap_or(f64::NAN);
            (format!("d{} w (a={a:.2})", k + 1), format!("d{} R", k + 1))
        };
        let w = r.transmit_beamformers.beam(s, k);
        curves.push((w_label, angles.iter().map(|t| array_gain(w, spacing, t.to_radians().cos())).collect()));
        if let Some(list) = streams(k) {
            if list.is_empty() {
                notes.push(if k_count == 1 { "stream: R = 0".to_string() } else { format!("d{}: R = 0", k + 1) });
            } else {
                let g = angles.iter().map(|t| list.iter().map(|v| array_gain(v, spacing, t.to_radians().cos())).sum()).collect();
                curves.push((r_label, g));
            }
        }
    }
    let peak = curves.iter().flat_map(|(_, g)| g.iter().copied()).fold(0.0, f64::max);
    let floor = dbm(peak) - 60.0;
    let lines: Vec<Line> = curves
        .into_iter()
        .enumerate()
        .map(|(i, (label, g))| Line {
            label,
            color: PALETTE[i % PALETTE.len()],
            points: angles.iter().zip(&g).map(|(&t, &p)| Some((t, dbm(p).max(floor)))).collect(),
            markers: false,
            width: 2,
        })
        .collect();
    let mut markers = Vec::new();
    let device_nodes = scenario.device_nodes();
    for (k, (node, _)) in device_nodes.iter().enumerate() {
        let name = if device_nodes.len() > 1 { format!("d{}", k + 1) } else { "device".into() };
        // Greens, one per device.
        const GREENS: [RGBColor; 4] = [RGBColor(0, 128, 0), RGBColor(90, 190, 60), RGBColor(0, 80, 40), RGBColor(150, 200, 0)];
        let x = direction_deg(q, node.at(s), h);
        markers.push(Marker { label: format!("{name} {x:.1}°"), color: GREENS[k % GREENS.len()], x });
    }
    markers.push(Marker { label: format!("target {:.1}°", direction_deg(q, scenario.target.at(s), h)), color: RGBColor(200, 0, 0), x: direction_deg(q, scenario.target.at(s), h) });
    for (j, e) in scenario.eavesdroppers.iter().enumerate() {
        markers.push(Marker { label: format!("eve {} {:.1}°", j + 1, direction_deg(q, e.at(s), h)), color: RGBColor(122, 81, 149), x: direction_deg(q, e.at(s), h) });
    }
    let title = format!("{title}, slot {slot} of {slots} (UAV at [{:.1}, {:.1}] m)", q[0], q[1]);
    series_svg(&title, "angle θ from the array (x) axis, cos θ = direction cosine (deg)", "|a(θ)ᴴw|², a(θ)ᴴRa(θ) (dBm)", Some((0.0, 180.0)), false, &lines, &markers, None, &notes)
}
