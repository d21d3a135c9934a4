//! PNG figures with plotters (fonts embedded, so no system font is needed), each
//! written atomically like every other output.

use crate::map::{Map, Outline};
use anyhow::anyhow;
use plotters::coord::types::RangedCoordf64;
use plotters::coord::Shift;
use plotters::prelude::*;
use std::path::Path;
use std::sync::Once;

type Area<'a> = DrawingArea<BitMapBackend<'a>, Shift>;

/// Draws a `size` PNG at `path` atomically.
fn render(
    path: &Path,
    size: (u32, u32),
    draw: impl FnOnce(&Area) -> anyhow::Result<()>,
) -> anyhow::Result<()> {
    fonts();
    crate::files::write_atomic_with(path, |tmp| {
        let root = BitMapBackend::new(tmp, size).into_drawing_area();
        root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
        draw(&root)?;
        root.present().map_err(|e| anyhow!("{e}"))?;
        Ok(())
    })
}

static FONT: Once = Once::new();

fn fonts() {
    FONT.call_once(|| {
        let _ = plotters::style::register_font(
            "sans-serif",
            FontStyle::Normal,
            dejavu::sans::regular(),
        );
    });
}

const COLORS: [RGBColor; 8] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
];

/// One latency distribution of the bench: a policy, and how it was reached.
pub struct LatencySeries {
    pub policy: String,
    /// `None` for compute in process; `Some("spin")` or `Some("event")` for round trips.
    pub mode: Option<&'static str>,
    pub samples: Vec<u64>,
}

/// `bench.png`: the CDFs of compute (left) and of round trips (right), one colour per
/// policy in both panels (round trips: spin solid, event dashed), time in ns/us/ms.
pub fn latency_cdf(path: &Path, title: &str, series: &[LatencySeries]) -> anyhow::Result<()> {
    let mut policies: Vec<&str> = Vec::new();
    for s in series {
        if !policies.contains(&s.policy.as_str()) {
            policies.push(&s.policy);
        }
    }
    let colour =
        |p: &str| COLORS[policies.iter().position(|q| *q == p).unwrap_or(0) % COLORS.len()];
    render(path, (1400, 620), |root| {
        let (title_area, body) = root.split_vertically(40);
        title_area
            .titled(title, ("sans-serif", 24))
            .map_err(|e| anyhow!("{e}"))?;
        let (left, right) = body.split_horizontally(700);
        let compute: Vec<&LatencySeries> = series.iter().filter(|s| s.mode.is_none()).collect();
        let trips: Vec<&LatencySeries> = series.iter().filter(|s| s.mode.is_some()).collect();
        cdf_panel(&left, "compute, in process", &compute, &colour)?;
        cdf_panel(
            &right,
            "round trip through a controller process",
            &trips,
            &colour,
        )
    })
}

/// A duration in ns as people read it.
fn duration_label(ns: f64) -> String {
    if ns >= 1e6 {
        format!("{} ms", trim(ns / 1e6))
    } else if ns >= 1e3 {
        format!("{} us", trim(ns / 1e3))
    } else {
        format!("{} ns", trim(ns))
    }
}

fn trim(v: f64) -> String {
    let s = format!("{v:.1}");
    s.strip_suffix(".0").unwrap_or(&s).to_string()
}

fn cdf_panel(
    area: &Area,
    title: &str,
    series: &[&LatencySeries],
    colour: &dyn Fn(&str) -> RGBColor,
) -> anyhow::Result<()> {
    let all = || series.iter().flat_map(|s| s.samples.iter()).copied();
    let lo = all().min().unwrap_or(1).max(1) as f64;
    let hi = all().max().unwrap_or(10).max(2) as f64;
    let mut chart = ChartBuilder::on(area)
        .caption(title, ("sans-serif", 20))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(55)
        .build_cartesian_2d((lo * 0.8..hi * 1.2).log_scale(), 0.0..1.0)
        .map_err(|e| anyhow!("{e}"))?;
    chart
        .configure_mesh()
        .x_desc("time per call, log scale")
        .y_desc("fraction of calls <= x")
        .x_label_formatter(&|v| duration_label(*v))
        .draw()
        .map_err(|e| anyhow!("{e}"))?;
    for s in series {
        let mut v = s.samples.clone();
        v.sort_unstable();
        let n = v.len().max(1) as f64;
        let step = (v.len() / 2000).max(1);
        let pts: Vec<(f64, f64)> = v
            .iter()
            .enumerate()
            .step_by(step)
            .map(|(i, x)| ((*x).max(1) as f64, (i + 1) as f64 / n))
            .collect();
        let c = colour(&s.policy);
        let label = match s.mode {
            Some(mode) => format!("{} ({mode})", s.policy),
            None => s.policy.clone(),
        };
        let dashed = s.mode == Some("event");
        let style = c.stroke_width(2);
        if dashed {
            chart
                .draw_series(DashedLineSeries::new(pts, 8, 5, style))
                .map_err(|e| anyhow!("{e}"))?
        } else {
            chart
                .draw_series(LineSeries::new(pts, style))
                .map_err(|e| anyhow!("{e}"))?
        }
        .label(label)
        .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .position(SeriesLabelPosition::LowerRight)
        .draw()
        .map_err(|e| anyhow!("{e}"))?;
    Ok(())
}

/// One trajectory: (x1, x2) points and whether it collided.
pub struct Track {
    /// The states along the trajectory (projected onto each plane of the map).
    pub states: Vec<Vec<f64>>,
    pub collided: bool,
}

/// The paper's Figure 1 style: obstacles and goal to scale, X0, trajectories.
pub fn trajectories(
    path: &Path,
    title: &str,
    sc: &cbfd_core::Model,
    tracks: &[Track],
) -> anyhow::Result<()> {
    render(path, (800, 800), |root| {
        trajectories_on(root, title, sc, tracks)
    })
}

type MapChart<'a, 'b> =
    ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// A chart of the map: its axes, every drawable barrier, the goal and `X0`.
fn map_chart<'a, 'b>(
    root: &'a Area<'b>,
    title: &str,
    map: &Map,
) -> anyhow::Result<MapChart<'a, 'b>> {
    let [xmin, xmax, ymin, ymax] = map.bounds;
    let mut chart = ChartBuilder::on(root)
        .caption(title, ("sans-serif", 22))
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(45)
        .build_cartesian_2d(xmin..xmax, ymin..ymax)
        .map_err(|e| anyhow!("{e}"))?;
    let axis = |k: usize| -> String {
        let names: Vec<&str> = map.axis_names.iter().map(|a| a[k].as_str()).collect();
        names.join(" / ")
    };
    chart
        .configure_mesh()
        .x_desc(axis(0))
        .y_desc(axis(1))
        .draw()
        .map_err(|e| anyhow!("{e}"))?;
    let tuples =
        |l: Vec<[f64; 2]>| -> Vec<(f64, f64)> { l.into_iter().map(|p| (p[0], p[1])).collect() };
    let red = RGBColor(220, 60, 60);
    for b in &map.boundaries {
        match &b.outline {
            Outline::Circle { .. } => {
                for l in b.outline.polylines() {
                    chart
                        .draw_series(std::iter::once(Polygon::new(
                            tuples(l),
                            red.mix(0.5).filled(),
                        )))
                        .map_err(|e| anyhow!("{e}"))?;
                }
            }
            Outline::Traced(_) => {
                for l in b.outline.polylines() {
                    chart
                        .draw_series(LineSeries::new(tuples(l), red.stroke_width(2)))
                        .map_err(|e| anyhow!("{e}"))?;
                }
            }
        }
    }
    for (c, r) in &map.goals {
        let goal = Outline::Circle {
            center: *c,
            radius: *r,
        };
        for l in goal.polylines() {
            chart
                .draw_series(std::iter::once(Polygon::new(
                    tuples(l),
                    RGBColor(60, 170, 60).mix(0.5).filled(),
                )))
                .map_err(|e| anyhow!("{e}"))?;
        }
    }
    for (lo, hi) in &map.initial {
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(lo[0], lo[1]), (hi[0], hi[1])],
                RGBColor(60, 60, 200).stroke_width(2),
            )))
            .map_err(|e| anyhow!("{e}"))?;
    }
    Ok(chart)
}

fn trajectories_on(
    root: &Area,
    title: &str,
    sc: &cbfd_core::Model,
    tracks: &[Track],
) -> anyhow::Result<()> {
    let map = Map::of(sc);
    let mut chart = map_chart(root, title, &map)?;
    for t in tracks {
        let c = if t.collided {
            RGBColor(200, 0, 0)
        } else {
            RGBColor(30, 30, 30)
        };
        for plane in 0..map.planes.len() {
            let line = t.states.iter().map(|x| {
                let p = map.points(x)[plane];
                (p[0], p[1])
            });
            chart
                .draw_series(LineSeries::new(line, c.mix(0.7).stroke_width(1)))
                .map_err(|e| anyhow!("{e}"))?;
        }
    }
    Ok(())
}

/// The certificate on the map: each box of `cbfd certify` projected onto the map's
/// first plane, green where verified, blue where best control, grey where undecided, orange where no control
/// meets every row, red where falsified (drawn in that order, translucent: a region's
/// colour mixes the boxes above it).
pub fn certificate(
    path: &Path,
    title: &str,
    sc: &cbfd_core::Model,
    leaves: &[cbfd_core::certify::Leaf],
) -> anyhow::Result<()> {
    use cbfd_core::certify::Verdict;
    render(path, (800, 800), |root| {
        let map = Map::of(sc);
        let mut chart = map_chart(root, title, &map)?;
        let [a, b] = map.planes[0];
        for (verdict, colour, alpha) in [
            (Verdict::Verified, RGBColor(40, 170, 60), 0.25),
            (Verdict::BestControl, RGBColor(40, 110, 220), 0.3),
            (Verdict::Undecided, RGBColor(120, 120, 120), 0.25),
            (Verdict::ProvenInfeasible, RGBColor(230, 140, 0), 0.5),
            (Verdict::Falsified, RGBColor(210, 0, 0), 0.7),
        ] {
            let boxes = leaves.iter().filter(|l| l.verdict == verdict).map(|l| {
                Rectangle::new(
                    [(l.lower[a], l.lower[b]), (l.upper[a], l.upper[b])],
                    colour.mix(alpha).filled(),
                )
            });
            chart.draw_series(boxes).map_err(|e| anyhow!("{e}"))?;
        }
        Ok(())
    })
}

/// One panel of a heat map: a value in [0, 1] per (row, column), `None` when the
/// cell was not run. Green is `good`, and the colour is fully red at `bad` (a
/// safety panel wants 0.5 % to show, not to blend into 0 %).
pub struct HeatPanel<'a> {
    pub title: &'a str,
    pub values: Vec<Vec<Option<f64>>>,
    pub good: f64,
    pub bad: f64,
}

/// Side-by-side heat maps over the same rows and columns, each cell labelled in %.
pub fn heat_maps(
    path: &Path,
    rows: &[String],
    columns: &[String],
    panels: &[HeatPanel],
) -> anyhow::Result<()> {
    let (cell_w, cell_h) = (120u32, 48u32);
    let panel_w = 140 + cell_w * columns.len() as u32;
    let height = 110 + cell_h * rows.len() as u32;
    render(
        path,
        (panel_w * panels.len().max(1) as u32, height),
        |root| {
            let areas = root.split_evenly((1, panels.len().max(1)));
            for (area, panel) in areas.iter().zip(panels) {
                heat_panel(area, rows, columns, panel)?;
            }
            Ok(())
        },
    )
}

fn heat_panel(
    area: &Area,
    rows: &[String],
    columns: &[String],
    p: &HeatPanel,
) -> anyhow::Result<()> {
    let (nc, nr) = (columns.len() as f64, rows.len() as f64);
    let mut chart = ChartBuilder::on(area)
        .caption(p.title, ("sans-serif", 20))
        .margin(10)
        .x_label_area_size(40)
        .y_label_area_size(100)
        .build_cartesian_2d(0.0..nc, 0.0..nr)
        .map_err(|e| anyhow!("{e}"))?;
    let col_label = |v: &f64| columns.get(*v as usize).cloned().unwrap_or_default();
    let row_label = |v: &f64| {
        rows.get((nr - 1.0 - v.floor()) as usize)
            .cloned()
            .unwrap_or_default()
    };
    chart
        .configure_mesh()
        .disable_mesh()
        .x_labels(columns.len() * 2 + 1)
        .y_labels(rows.len() * 2 + 1)
        .x_label_formatter(&|v| {
            if v.fract() == 0.5 {
                col_label(v)
            } else {
                String::new()
            }
        })
        .y_label_formatter(&|v| {
            if v.fract() == 0.5 {
                row_label(v)
            } else {
                String::new()
            }
        })
        .label_style(("sans-serif", 13))
        .draw()
        .map_err(|e| anyhow!("{e}"))?;
    for (r, row) in p.values.iter().enumerate() {
        for (c, v) in row.iter().enumerate() {
            let y = nr - 1.0 - r as f64;
            let (fill, text) = match v {
                None => (RGBColor(235, 235, 235), "-".to_string()),
                Some(v) => {
                    let t = if *v == p.good {
                        1.0
                    } else {
                        // Anything off the ideal is visibly off it.
                        (0.75 * (1.0 - (v - p.good) / (p.bad - p.good))).clamp(0.0, 0.75)
                    };
                    let color = RGBColor(
                        (230.0 - 170.0 * t) as u8,
                        (80.0 + 120.0 * t) as u8,
                        (80.0 - 10.0 * t) as u8,
                    );
                    (color, format!("{:.1}%", 100.0 * v))
                }
            };
            let cell = [(c as f64, y), (c as f64 + 1.0, y + 1.0)];
            chart
                .draw_series(std::iter::once(Rectangle::new(cell, fill.filled())))
                .map_err(|e| anyhow!("{e}"))?;
            chart
                .draw_series(std::iter::once(Text::new(
                    text,
                    (c as f64 + 0.3, y + 0.6),
                    ("sans-serif", 15).into_font().color(&BLACK),
                )))
                .map_err(|e| anyhow!("{e}"))?;
        }
    }
    Ok(())
}
