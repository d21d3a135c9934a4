//! What the map shows, for the Rerun recording and the PNG figures alike: one plane per
//! pair of position states (`[map] positions`, default the first two states), each
//! barrier's boundary `h = 0` in the plane of the states it reads (a circle exactly;
//! any other barrier traced by marching squares), the goal and `X0`.

use cbfd_core::barrier::Shape;
use cbfd_core::Model;

/// Cells per axis of the grid on which a boundary is traced.
const GRID: usize = 160;

/// A barrier's boundary in one plane.
pub enum Outline {
    Circle {
        center: [f64; 2],
        radius: f64,
    },
    /// Line segments of `h = 0` on the map's grid.
    Traced(Vec<[[f64; 2]; 2]>),
}

pub struct Boundary {
    pub barrier: String,
    pub plane: usize,
    pub outline: Outline,
}

pub struct Map {
    /// The state indices of each plane's horizontal and vertical axis.
    pub planes: Vec<[usize; 2]>,
    pub axis_names: Vec<[String; 2]>,
    pub boundaries: Vec<Boundary>,
    /// The goal's centre and radius in each plane that shows it.
    pub goals: Vec<([f64; 2], f64)>,
    /// `X0` in each plane: lower corner, upper corner.
    pub initial: Vec<([f64; 2], [f64; 2])>,
    /// `[x_min, x_max, y_min, y_max]` shared by every plane.
    pub bounds: [f64; 4],
}

impl Map {
    pub fn of(model: &Model) -> Map {
        let names = model.state_names();
        let planes = model.map_positions.clone();
        let axis_names = planes
            .iter()
            .map(|[a, b]| [names[*a].clone(), names[*b].clone()])
            .collect();
        let x0 = &model.initial;
        let initial: Vec<_> = planes
            .iter()
            .map(|[a, b]| ([x0.lower[*a], x0.lower[*b]], [x0.upper[*a], x0.upper[*b]]))
            .collect();
        let goals: Vec<_> = model
            .goal
            .iter()
            .flat_map(|g| {
                planes.iter().filter_map(move |[a, b]| {
                    let ia = g.states.iter().position(|s| s == a)?;
                    let ib = g.states.iter().position(|s| s == b)?;
                    Some(([g.center[ia], g.center[ib]], g.radius_sq.sqrt()))
                })
            })
            .collect();
        let mut circles = Vec::new();
        let mut traced = Vec::new();
        for b in &model.barriers {
            let reads: Vec<usize> = match &b.shape {
                Shape::Circle { states, .. } => states.clone(),
                Shape::HalfSpace { normal, .. } => {
                    (0..normal.len()).filter(|i| normal[*i] != 0.0).collect()
                }
                Shape::Expr { program, .. } => program.variables(),
            };
            let Some(plane) = planes
                .iter()
                .position(|p| !reads.is_empty() && reads.iter().all(|s| p.contains(s)))
            else {
                continue;
            };
            match &b.shape {
                Shape::Circle {
                    states,
                    center,
                    radius_sq,
                } if states.len() == 2 => {
                    let swap = states[0] != planes[plane][0];
                    let c = if swap {
                        [center[1], center[0]]
                    } else {
                        [center[0], center[1]]
                    };
                    circles.push(Boundary {
                        barrier: b.name.clone(),
                        plane,
                        outline: Outline::Circle {
                            center: c,
                            radius: radius_sq.sqrt(),
                        },
                    });
                }
                _ => traced.push((b, plane)),
            }
        }
        // The picture holds X0, the goal and the circles, with a margin.
        let mut bounds = [
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ];
        let mut include = |p: [f64; 2], r: f64| {
            bounds[0] = bounds[0].min(p[0] - r);
            bounds[1] = bounds[1].max(p[0] + r);
            bounds[2] = bounds[2].min(p[1] - r);
            bounds[3] = bounds[3].max(p[1] + r);
        };
        for (lo, hi) in &initial {
            include(*lo, 0.0);
            include(*hi, 0.0);
        }
        for (c, r) in &goals {
            include(*c, *r);
        }
        for c in &circles {
            if let Outline::Circle { center, radius } = c.outline {
                include(center, radius);
            }
        }
        let pad = 0.08 * (bounds[1] - bounds[0]).max(bounds[3] - bounds[2]).max(1.0);
        let bounds = [
            bounds[0] - pad,
            bounds[1] + pad,
            bounds[2] - pad,
            bounds[3] + pad,
        ];
        let mut boundaries = circles;
        for (b, plane) in traced {
            // The other states do not change `h` (it reads only this plane's).
            let mut x: Vec<f64> = (0..model.system.n())
                .map(|i| 0.5 * (x0.lower[i] + x0.upper[i]))
                .collect();
            let [a, bx] = planes[plane];
            let segments = trace_zero(&bounds, |p| {
                x[a] = p[0];
                x[bx] = p[1];
                b.h(&x)
            });
            boundaries.push(Boundary {
                barrier: b.name.clone(),
                plane,
                outline: Outline::Traced(segments),
            });
        }
        Map {
            planes,
            axis_names,
            boundaries,
            goals,
            initial,
            bounds,
        }
    }

    /// A state's point in each plane.
    pub fn points(&self, x: &[f64]) -> Vec<[f64; 2]> {
        self.planes.iter().map(|[a, b]| [x[*a], x[*b]]).collect()
    }
}

impl Outline {
    /// The outline as polylines.
    pub fn polylines(&self) -> Vec<Vec<[f64; 2]>> {
        match self {
            Outline::Circle { center, radius } => vec![(0..=72)
                .map(|k| {
                    let a = k as f64 / 72.0 * std::f64::consts::TAU;
                    [center[0] + radius * a.cos(), center[1] + radius * a.sin()]
                })
                .collect()],
            Outline::Traced(segments) => segments.iter().map(|s| s.to_vec()).collect(),
        }
    }
}

/// The segments of `h = 0` over `bounds` by marching squares on a `GRID x GRID` grid,
/// each crossing placed by linear interpolation along its cell edge.
fn trace_zero(bounds: &[f64; 4], mut h: impl FnMut([f64; 2]) -> f64) -> Vec<[[f64; 2]; 2]> {
    let (dx, dy) = (
        (bounds[1] - bounds[0]) / GRID as f64,
        (bounds[3] - bounds[2]) / GRID as f64,
    );
    let at = |i: usize, j: usize| [bounds[0] + i as f64 * dx, bounds[2] + j as f64 * dy];
    let mut values = vec![0.0; (GRID + 1) * (GRID + 1)];
    for j in 0..=GRID {
        for i in 0..=GRID {
            values[j * (GRID + 1) + i] = h(at(i, j));
        }
    }
    let v = |i: usize, j: usize| values[j * (GRID + 1) + i];
    let mut segments = Vec::new();
    for j in 0..GRID {
        for i in 0..GRID {
            // Corners counter-clockwise from the lower left, and the edges between them.
            let corners = [(i, j), (i + 1, j), (i + 1, j + 1), (i, j + 1)];
            let mut crossings = Vec::with_capacity(4);
            for e in 0..4 {
                let (p, q) = (corners[e], corners[(e + 1) % 4]);
                let (hp, hq) = (v(p.0, p.1), v(q.0, q.1));
                if !(hp.is_finite() && hq.is_finite()) || (hp < 0.0) == (hq < 0.0) {
                    continue;
                }
                let t = hp / (hp - hq);
                let (a, b) = (at(p.0, p.1), at(q.0, q.1));
                crossings.push([a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])]);
            }
            match crossings.len() {
                2 => segments.push([crossings[0], crossings[1]]),
                // A saddle: pair the crossings by the sign at the cell's centre.
                4 => {
                    let centre = (v(i, j) + v(i + 1, j) + v(i + 1, j + 1) + v(i, j + 1)) / 4.0;
                    if (centre < 0.0) == (v(i, j) < 0.0) {
                        segments.push([crossings[0], crossings[1]]);
                        segments.push([crossings[2], crossings[3]]);
                    } else {
                        segments.push([crossings[0], crossings[3]]);
                        segments.push([crossings[1], crossings[2]]);
                    }
                }
                _ => {}
            }
        }
    }
    segments
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_traced_circle_lies_on_the_circle() {
        let segments = trace_zero(&[0.0, 10.0, 0.0, 10.0], |p| {
            (p[0] - 4.0).powi(2) + (p[1] - 2.5).powi(2) - 0.7
        });
        assert!(segments.len() > 20);
        for s in &segments {
            for p in s {
                let r = ((p[0] - 4.0).powi(2) + (p[1] - 2.5).powi(2)).sqrt();
                assert!((r - 0.7f64.sqrt()).abs() < 0.01, "{p:?} at radius {r}");
            }
        }
    }
}
