//! That the boxes of a leaves file tile the region: the parts' root boxes are slabs
//! of it in order, and each root splits, by the certifier's documented rule, into
//! exactly the boxes listed, each once.

type Corners = (Vec<f64>, Vec<f64>);

/// The side of `[lo, hi]` widest relative to the region's `width` (the last of equal
/// ones): where the certifier splits.
fn split_side(lo: &[f64], hi: &[f64], width: &[f64]) -> usize {
    let mut best = 0;
    for i in 0..lo.len() {
        if (hi[i] - lo[i]) / width[i] >= (hi[best] - lo[best]) / width[best] {
            best = i;
        }
    }
    best
}

/// Whether the roots are the region cut into slabs along one side, in order.
fn roots_tile(region: &Corners, roots: &[Corners]) -> Result<(), String> {
    let n = region.0.len();
    let Some(first) = roots.first() else {
        return Err("no root boxes".into());
    };
    if roots.iter().any(|(lo, hi)| lo.len() != n || hi.len() != n) {
        return Err("a root box has the wrong dimension".into());
    }
    if roots.len() == 1 {
        return if *first == *region {
            Ok(())
        } else {
            Err("the root box is not the region".into())
        };
    }
    let axis = (0..n)
        .find(|&i| first.1[i] != region.1[i])
        .ok_or("the roots do not cut the region")?;
    for (k, (lo, hi)) in roots.iter().enumerate() {
        for i in (0..n).filter(|i| *i != axis) {
            if lo[i] != region.0[i] || hi[i] != region.1[i] {
                return Err(format!("root {k} is not a slab of the region"));
            }
        }
        let start = if k == 0 {
            region.0[axis]
        } else {
            roots[k - 1].1[axis]
        };
        if lo[axis] != start || lo[axis] >= hi[axis] {
            return Err(format!("root {k} does not start where the one before ends"));
        }
    }
    if roots[roots.len() - 1].1[axis] != region.1[axis] {
        return Err("the last root does not end at the region's side".into());
    }
    Ok(())
}

/// `Ok` when `boxes` tile `region` from `roots`; else what is wrong. Each node of the
/// splitting hands its boxes to its halves; a node with none is not covered, a box
/// across a node's cut is not a box of the splitting, and a node that is a box must
/// hold no other.
pub fn check(region: &Corners, roots: &[Corners], boxes: &[Corners]) -> Result<(), String> {
    roots_tile(region, roots)?;
    let n = region.0.len();
    if let Some(k) = boxes
        .iter()
        .position(|(lo, hi)| lo.len() != n || hi.len() != n)
    {
        return Err(format!("box {k} has the wrong dimension"));
    }
    let width: Vec<f64> = (0..n)
        .map(|i| (region.1[i] - region.0[i]).max(1e-12))
        .collect();
    let inside = |k: usize, lo: &[f64], hi: &[f64]| {
        (0..n).all(|i| lo[i] <= boxes[k].0[i] && boxes[k].1[i] <= hi[i])
    };
    let mut stack: Vec<(Vec<f64>, Vec<f64>, Vec<usize>)> = Vec::new();
    for (lo, hi) in roots {
        let mine: Vec<usize> = (0..boxes.len()).filter(|k| inside(*k, lo, hi)).collect();
        stack.push((lo.clone(), hi.clone(), mine));
    }
    let mut placed = 0usize;
    while let Some((lo, hi, mine)) = stack.pop() {
        match mine.as_slice() {
            [] => {
                return Err(format!(
                    "no box covers the part of the region at {lo:?}..{hi:?}"
                ))
            }
            [k] if boxes[*k].0 == lo && boxes[*k].1 == hi => {
                placed += 1;
                continue;
            }
            _ => {}
        }
        if let Some(k) = mine
            .iter()
            .find(|k| boxes[**k].0 == lo && boxes[**k].1 == hi)
        {
            return Err(format!("box {k} overlaps other boxes"));
        }
        let i = split_side(&lo, &hi, &width);
        let mid = 0.5 * (lo[i] + hi[i]);
        if !(lo[i] < mid && mid < hi[i]) {
            return Err(format!(
                "the boxes at {lo:?}..{hi:?} do not split from the region"
            ));
        }
        let (mut left, mut right) = (Vec::new(), Vec::new());
        for k in mine {
            if boxes[k].1[i] <= mid {
                left.push(k);
            } else if boxes[k].0[i] >= mid {
                right.push(k);
            } else {
                return Err(format!("box {k} is not a box of the splitting"));
            }
        }
        let (mut hi_left, mut lo_right) = (hi.clone(), lo.clone());
        hi_left[i] = mid;
        lo_right[i] = mid;
        stack.push((lo_right, hi, right));
        stack.push((lo, hi_left, left));
    }
    if placed != boxes.len() {
        return Err(format!(
            "{} of the {} boxes lie outside the root boxes",
            boxes.len() - placed,
            boxes.len()
        ));
    }
    Ok(())
}
