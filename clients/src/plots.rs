//! PNG figures with plotters (fonts embedded, so no system font is needed).

use anyhow::anyhow;
use plotters::prelude::*;
use std::path::Path;
use std::sync::Once;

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

/// Empirical CDFs of latency samples (ns) on a log axis, one curve per series.
pub fn latency_cdf(path: &Path, title: &str, series: &[(String, Vec<u64>)]) -> anyhow::Result<()> {
    fonts();
    let root = BitMapBackend::new(path, (1000, 600)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
    let lo = series
        .iter()
        .flat_map(|s| s.1.iter())
        .copied()
        .min()
        .unwrap_or(1)
        .max(1) as f64;
    let hi = series
        .iter()
        .flat_map(|s| s.1.iter())
        .copied()
        .max()
        .unwrap_or(10)
        .max(2) as f64;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 24))
        .margin(15)
        .x_label_area_size(45)
        .y_label_area_size(55)
        .build_cartesian_2d((lo * 0.8..hi * 1.2).log_scale(), 0.0..1.0)
        .map_err(|e| anyhow!("{e}"))?;
    chart
        .configure_mesh()
        .x_desc("latency [ns], log scale")
        .y_desc("fraction of samples <= x")
        .draw()
        .map_err(|e| anyhow!("{e}"))?;
    for (k, (name, v)) in series.iter().enumerate() {
        let mut s = v.clone();
        s.sort_unstable();
        let n = s.len().max(1) as f64;
        let step = (s.len() / 2000).max(1);
        let pts: Vec<(f64, f64)> = s
            .iter()
            .enumerate()
            .step_by(step)
            .map(|(i, x)| ((*x).max(1) as f64, (i + 1) as f64 / n))
            .collect();
        let c = COLORS[k % COLORS.len()];
        chart
            .draw_series(LineSeries::new(pts, c.stroke_width(2)))
            .map_err(|e| anyhow!("{e}"))?
            .label(name.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2)));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .position(SeriesLabelPosition::LowerRight)
        .draw()
        .map_err(|e| anyhow!("{e}"))?;
    root.present().map_err(|e| anyhow!("{e}"))?;
    Ok(())
}

/// One trajectory: (x1, x2) points and whether it collided.
pub struct Track {
    pub points: Vec<(f64, f64)>,
    pub collided: bool,
}

/// The paper's Figure 1 style: obstacles and goal to scale, X0, trajectories.
pub fn trajectories(
    path: &Path,
    title: &str,
    sc: &cbfd_core::Scenario,
    tracks: &[Track],
) -> anyhow::Result<()> {
    use cbfd_core::barrier::Shape;
    fonts();
    let root = BitMapBackend::new(path, (800, 800)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow!("{e}"))?;
    let (xmin, xmax, ymin, ymax) = (-0.5, 10.5, -0.5, 12.0);
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 22))
        .margin(15)
        .x_label_area_size(40)
        .y_label_area_size(45)
        .build_cartesian_2d(xmin..xmax, ymin..ymax)
        .map_err(|e| anyhow!("{e}"))?;
    chart
        .configure_mesh()
        .x_desc("x1")
        .y_desc("x2")
        .draw()
        .map_err(|e| anyhow!("{e}"))?;
    let circle = |c: (f64, f64), r: f64| -> Vec<(f64, f64)> {
        (0..=72)
            .map(|k| {
                let a = k as f64 / 72.0 * std::f64::consts::TAU;
                (c.0 + r * a.cos(), c.1 + r * a.sin())
            })
            .collect()
    };
    for b in &sc.barriers {
        if let Shape::Circle {
            center,
            radius_sq,
            states,
        } = &b.shape
        {
            if states.len() == 2 {
                let pts = circle((center[0], center[1]), radius_sq.sqrt());
                chart
                    .draw_series(std::iter::once(Polygon::new(
                        pts,
                        RGBColor(220, 60, 60).mix(0.5).filled(),
                    )))
                    .map_err(|e| anyhow!("{e}"))?;
            }
        }
    }
    if let Some(g) = &sc.goal {
        if g.center.len() == 2 {
            let pts = circle((g.center[0], g.center[1]), g.radius_sq.sqrt());
            chart
                .draw_series(std::iter::once(Polygon::new(
                    pts,
                    RGBColor(60, 170, 60).mix(0.5).filled(),
                )))
                .map_err(|e| anyhow!("{e}"))?;
        }
    }
    let x0 = &sc.initial;
    chart
        .draw_series(std::iter::once(Rectangle::new(
            [(x0.lower[0], x0.lower[1]), (x0.upper[0], x0.upper[1])],
            RGBColor(60, 60, 200).stroke_width(2),
        )))
        .map_err(|e| anyhow!("{e}"))?;
    for t in tracks {
        let c = if t.collided {
            RGBColor(200, 0, 0)
        } else {
            RGBColor(30, 30, 30)
        };
        chart
            .draw_series(LineSeries::new(
                t.points.iter().copied(),
                c.mix(0.7).stroke_width(1),
            ))
            .map_err(|e| anyhow!("{e}"))?;
    }
    root.present().map_err(|e| anyhow!("{e}"))?;
    Ok(())
}
