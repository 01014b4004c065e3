//! Camera geometry and point-set operations for the 3D scene encoding.
//!
//! Everything here works on plain arrays: the model turns the results into tensors. Point
//! sets are small (one point per vision patch, a few hundred), so the neighbourhood searches
//! are exact brute force: O(seeds x points) distance evaluations take tens of microseconds,
//! and unlike bucketed k-d trees they cannot fail on the many exactly coplanar points a
//! tabletop depth map produces.

use nalgebra::{Matrix4, Point3, Vector3};
use verispace_common::Intrinsics;

/// Which depth samples count as measurements.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DepthRange {
    /// Nearer than this (metres) is invalid; a `0` sample is always invalid.
    pub min_m: f32,
    /// Farther than this (metres) is invalid.
    pub max_m: f32,
}

impl Default for DepthRange {
    fn default() -> Self {
        DepthRange {
            min_m: 0.05,
            max_m: 5.0,
        }
    }
}

impl DepthRange {
    /// Whether `d` is a usable depth: finite and within the range.
    pub fn accepts(&self, d: f32) -> bool {
        d.is_finite() && d >= self.min_m && d <= self.max_m && d > 0.0
    }
}

/// A dense map of 3D points in the robot base frame, one per depth pixel.
#[derive(Clone, Debug, PartialEq)]
pub struct PointMap {
    pub width: usize,
    pub height: usize,
    /// Row-major points in the base frame; `[0, 0, 0]` where the depth is invalid.
    pub points: Vec<[f32; 3]>,
    /// Camera-frame depth per pixel, `0` where invalid (kept for the per-patch median).
    pub depth: Vec<f32>,
    /// Whether each pixel had a usable depth.
    pub valid: Vec<bool>,
}

/// Back-projects a metric depth map: pixel `(u, v)` with depth `d` is
/// `p_c = d * ((u + 0.5 - cx) / fx, (v + 0.5 - cy) / fy, 1)` in the camera's optical frame
/// (pixel centres at half-integers), then `p_b = T_base_cam * p_c`. Invalid depth (outside
/// `range`, zero, NaN, Inf) yields a zero point marked invalid, never a NaN.
pub fn back_project(
    depth_m: &[f32],
    width: usize,
    height: usize,
    k: &Intrinsics,
    cam_to_base: &[f32; 16],
    range: DepthRange,
) -> PointMap {
    assert_eq!(depth_m.len(), width * height, "depth map size");
    let t = Matrix4::from_row_slice(cam_to_base);
    let mut points = Vec::with_capacity(depth_m.len());
    let mut depth = Vec::with_capacity(depth_m.len());
    let mut valid = Vec::with_capacity(depth_m.len());
    for v in 0..height {
        for u in 0..width {
            let d = depth_m[v * width + u];
            if range.accepts(d) {
                let x = (u as f32 + 0.5 - k.cx) / k.fx * d;
                let y = (v as f32 + 0.5 - k.cy) / k.fy * d;
                let p = t.transform_point(&Point3::new(x, y, d));
                if p.coords.iter().all(|c| c.is_finite()) {
                    points.push([p.x, p.y, p.z]);
                    depth.push(d);
                    valid.push(true);
                    continue;
                }
            }
            points.push([0.0; 3]);
            depth.push(0.0);
            valid.push(false);
        }
    }
    PointMap {
        width,
        height,
        points,
        depth,
        valid,
    }
}

/// One 3D point per cell of a vision encoder's patch grid.
#[derive(Clone, Debug, PartialEq)]
pub struct PatchPoints {
    pub grid_w: usize,
    pub grid_h: usize,
    /// Row-major, one per patch; `[0, 0, 0]` for patches without valid depth.
    pub points: Vec<[f32; 3]>,
    /// Whether each patch had at least one valid depth pixel.
    pub valid: Vec<bool>,
}

/// Chooses each patch's point: among the patch's valid pixels, the one at the median camera
/// depth (the lower median for an even count). A real measured point, unlike a coordinate-wise
/// median, and robust to the flying pixels at depth edges that pull a mean off every surface.
/// Patch `(i, j)` of a `grid_w x grid_h` grid covers source columns
/// `[j * W / grid_w, (j + 1) * W / grid_w)` and the matching rows, so any source resolution
/// maps onto the encoder's grid.
pub fn patch_points(map: &PointMap, grid_w: usize, grid_h: usize) -> PatchPoints {
    assert!(
        grid_w > 0 && grid_h > 0 && grid_w <= map.width && grid_h <= map.height,
        "patch grid"
    );
    let mut points = Vec::with_capacity(grid_w * grid_h);
    let mut valid = Vec::with_capacity(grid_w * grid_h);
    let mut cell: Vec<(f32, usize)> = Vec::new();
    for i in 0..grid_h {
        let (r0, r1) = (i * map.height / grid_h, (i + 1) * map.height / grid_h);
        for j in 0..grid_w {
            let (c0, c1) = (j * map.width / grid_w, (j + 1) * map.width / grid_w);
            cell.clear();
            for r in r0..r1 {
                for c in c0..c1 {
                    let idx = r * map.width + c;
                    if map.valid[idx] {
                        cell.push((map.depth[idx], idx));
                    }
                }
            }
            if cell.is_empty() {
                points.push([0.0; 3]);
                valid.push(false);
            } else {
                let mid = (cell.len() - 1) / 2;
                cell.select_nth_unstable_by(mid, |a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                points.push(map.points[cell[mid].1]);
                valid.push(true);
            }
        }
    }
    PatchPoints {
        grid_w,
        grid_h,
        points,
        valid,
    }
}

fn dist2(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    (Vector3::from(*a) - Vector3::from(*b)).norm_squared()
}

/// Farthest point sampling over the valid points: starts at the first valid point, then
/// repeatedly takes the point farthest from those already chosen (ties to the lowest index).
/// Returns up to `n` distinct indices (fewer when there are fewer valid points).
pub fn farthest_point_sampling(points: &[[f32; 3]], valid: &[bool], n: usize) -> Vec<usize> {
    let candidates: Vec<usize> = (0..points.len()).filter(|&i| valid[i]).collect();
    let Some(&first) = candidates.first() else {
        return Vec::new();
    };
    let n = n.min(candidates.len());
    let mut chosen = Vec::with_capacity(n);
    let mut nearest = vec![f32::INFINITY; points.len()];
    let mut taken = vec![false; points.len()];
    let mut next = first;
    while chosen.len() < n {
        chosen.push(next);
        taken[next] = true;
        let mut best: Option<(f32, usize)> = None;
        for &i in &candidates {
            if taken[i] {
                continue;
            }
            nearest[i] = nearest[i].min(dist2(&points[i], &points[next]));
            if best.is_none_or(|(d, _)| nearest[i] > d) {
                best = Some((nearest[i], i));
            }
        }
        match best {
            Some((_, i)) => next = i,
            None => break,
        }
    }
    chosen
}

/// For each seed, the valid points within `radius` of it (distance <= radius, the seed
/// included), nearest first (ties to the lower index), at most `max_neighbours` of them.
pub fn ball_query(
    points: &[[f32; 3]],
    valid: &[bool],
    seeds: &[usize],
    radius: f32,
    max_neighbours: usize,
) -> Vec<Vec<usize>> {
    let r2 = radius * radius;
    seeds
        .iter()
        .map(|&s| {
            let mut within: Vec<(f32, usize)> = (0..points.len())
                .filter(|&i| valid[i])
                .map(|i| (dist2(&points[i], &points[s]), i))
                .filter(|(d, _)| *d <= r2)
                .collect();
            within.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            within.truncate(max_neighbours);
            within.into_iter().map(|(_, i)| i).collect()
        })
        .collect()
}

/// The height of the highest of `points` (base frame, z up) that lies within horizontal
/// distance `radius` of `(x, y)` and lower than `below_z`: the top of whatever the camera sees
/// under a point above the table. `None` where no point lies there (beyond the table's edge,
/// or hidden from the camera). Brute force, as the neighbourhood searches above: a few
/// hundred thousand comparisons for a full-resolution depth map and a handful of queries.
pub fn surface_height_below(
    points: &[[f32; 3]],
    (x, y): (f32, f32),
    radius: f32,
    below_z: f32,
) -> Option<f32> {
    let r2 = radius * radius;
    points
        .iter()
        .filter(|p| p[2] < below_z && (p[0] - x).powi(2) + (p[1] - y).powi(2) <= r2)
        .map(|p| p[2])
        .max_by(f32::total_cmp)
}

/// Groups the valid points by the cubic voxel of side `voxel` that contains them, for the
/// voxel-aggregation ablation. Groups come in voxel order (x, then y, then z) and hold indices
/// in increasing order.
pub fn voxel_groups(points: &[[f32; 3]], valid: &[bool], voxel: f32) -> Vec<Vec<usize>> {
    assert!(voxel > 0.0 && voxel.is_finite(), "voxel size");
    let mut groups: std::collections::BTreeMap<[i64; 3], Vec<usize>> = Default::default();
    for (i, p) in points.iter().enumerate().filter(|(i, _)| valid[*i]) {
        let key = [0, 1, 2].map(|a| (p[a] / voxel).floor() as i64);
        groups.entry(key).or_default().push(i);
    }
    groups.into_values().collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    const IDENTITY: [f32; 16] = [
        1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0,
    ];

    #[test]
    fn back_projection_matches_hand_computed_points() {
        // 2x2 image, fx = fy = 2, principal point at the image centre (1, 1).
        let k = Intrinsics {
            fx: 2.0,
            fy: 2.0,
            cx: 1.0,
            cy: 1.0,
        };
        // Camera 0.5 m above the base origin looking straight down: x_b = x_c, y_b = -y_c,
        // z_b = 0.5 - z_c.
        let t = [
            1.0, 0.0, 0.0, 0.1, 0.0, -1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.5, 0.0, 0.0, 0.0, 1.0,
        ];
        let map = back_project(
            &[0.4, 0.5, 0.0, f32::NAN],
            2,
            2,
            &k,
            &t,
            DepthRange::default(),
        );
        // Pixel (0, 0): centre (0.5, 0.5) -> x_c = (0.5 - 1) / 2 * 0.4 = -0.1, y_c = -0.1.
        let p = map.points[0];
        for (got, want) in p.iter().zip([0.1 - 0.1, 0.1, 0.5 - 0.4]) {
            assert!((got - want).abs() < 1e-6, "{p:?}");
        }
        // Pixel (1, 0): x_c = (1.5 - 1) / 2 * 0.5 = 0.125, y_c = -0.125.
        let p = map.points[1];
        for (got, want) in p.iter().zip([0.1 + 0.125, 0.125, 0.0]) {
            assert!((got - want).abs() < 1e-6, "{p:?}");
        }
        assert_eq!(map.valid, vec![true, true, false, false]);
        assert_eq!(map.points[2], [0.0; 3]);
    }

    #[test]
    fn masked_depth_never_yields_nan() {
        let k = Intrinsics {
            fx: 100.0,
            fy: 100.0,
            cx: 2.0,
            cy: 2.0,
        };
        let depth = [
            0.0,
            f32::NAN,
            f32::INFINITY,
            -1.0,
            9.0,
            0.01,
            1.0,
            f32::NEG_INFINITY,
            0.5,
        ];
        let map = back_project(&depth, 3, 3, &k, &IDENTITY, DepthRange::default());
        assert!(map.points.iter().flatten().all(|v| v.is_finite()));
        assert_eq!(map.valid.iter().filter(|v| **v).count(), 2);
        let patches = patch_points(&map, 3, 3);
        assert!(patches.points.iter().flatten().all(|v| v.is_finite()));
        assert_eq!(patches.valid, map.valid);
    }

    #[test]
    fn patch_point_is_the_median_depth_pixel() {
        let k = Intrinsics {
            fx: 1.0,
            fy: 1.0,
            cx: 0.0,
            cy: 0.0,
        };
        // One 2x2 patch with depths 1, 3, 2 and one invalid pixel: the median is 2.
        let map = back_project(
            &[1.0, 3.0, 2.0, 0.0],
            2,
            2,
            &k,
            &IDENTITY,
            DepthRange::default(),
        );
        let patches = patch_points(&map, 1, 1);
        assert!(patches.valid[0]);
        assert_eq!(patches.points[0], map.points[2]);
        assert!((patches.points[0][2] - 2.0).abs() < 1e-6);
    }

    fn cloud(n: usize, seed: u64) -> Vec<[f32; 3]> {
        let mut s = seed;
        let mut next = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32) / (1u64 << 24) as f32
        };
        (0..n)
            .map(|_| [next(), next(), (next() * 4.0).floor() / 4.0])
            .collect()
    }

    #[test]
    fn fps_matches_the_definition_and_picks_distinct_points() {
        let pts = cloud(300, 3);
        let mut valid = vec![true; pts.len()];
        valid[0] = false;
        valid[7] = false;
        let got = farthest_point_sampling(&pts, &valid, 32);
        // Brute force from the definition: each pick maximises the distance to the nearest
        // earlier pick.
        let mut reference = vec![1usize];
        while reference.len() < 32 {
            let mut best = (f32::NEG_INFINITY, usize::MAX);
            for i in (0..pts.len()).filter(|&i| valid[i] && !reference.contains(&i)) {
                let d = reference
                    .iter()
                    .map(|&j| dist2(&pts[i], &pts[j]))
                    .fold(f32::INFINITY, f32::min);
                if d > best.0 {
                    best = (d, i);
                }
            }
            reference.push(best.1);
        }
        assert_eq!(got, reference);
        let mut sorted = got.clone();
        sorted.sort();
        sorted.dedup();
        assert_eq!(sorted.len(), 32);
        assert!(!got.contains(&0) && !got.contains(&7));
        assert_eq!(farthest_point_sampling(&pts[..5], &[true; 5], 10).len(), 5);
        assert!(farthest_point_sampling(&pts[..5], &[false; 5], 3).is_empty());
    }

    #[test]
    fn ball_query_returns_exactly_the_points_within_r_capped() {
        // Coplanar points with repeated coordinates, as a tabletop gives.
        let mut pts = cloud(400, 9);
        for p in pts.iter_mut().take(100) {
            p[2] = 0.0;
        }
        let valid: Vec<bool> = (0..pts.len()).map(|i| i % 13 != 0).collect();
        let seeds = [1, 50, 120, 399];
        let r = 0.2;
        let uncapped = ball_query(&pts, &valid, &seeds, r, usize::MAX);
        for (s, got) in seeds.iter().zip(&uncapped) {
            let mut expected: Vec<usize> = (0..pts.len())
                .filter(|&i| valid[i] && dist2(&pts[i], &pts[*s]).sqrt() <= r)
                .collect();
            let mut sorted = got.clone();
            sorted.sort();
            expected.sort();
            assert_eq!(sorted, expected, "seed {s}");
            assert_eq!(got[0], *s, "the seed is its own nearest neighbour");
        }
        let capped = ball_query(&pts, &valid, &seeds, r, 8);
        for (c, u) in capped.iter().zip(&uncapped) {
            assert_eq!(c.len(), u.len().min(8));
            assert_eq!(&c[..], &u[..c.len()], "the cap keeps the nearest");
        }
    }

    #[test]
    fn surface_height_below_takes_the_highest_point_under_the_query_only() {
        let points = [
            [0.0, 0.0, 0.0],    // the table under the query
            [0.01, 0.0, 0.03],  // an object's top, within the radius
            [0.0, 0.005, 0.09], // the gripper's finger, above the cut-off
            [0.05, 0.0, 0.06],  // a taller object beside it, outside the radius
        ];
        let top = |x: f32, below: f32| surface_height_below(&points, (x, 0.0), 0.02, below);
        assert_eq!(top(0.0, 0.08), Some(0.03));
        assert_eq!(top(0.0, 0.1), Some(0.09));
        assert_eq!(
            top(0.0, 0.02),
            Some(0.0),
            "the object's top is not below 2 cm"
        );
        assert_eq!(top(0.05, 0.08), Some(0.06));
        assert_eq!(top(0.2, 0.08), None, "nothing measured there");
        assert_eq!(top(0.0, 0.0), None, "only points strictly below count");
    }

    #[test]
    fn voxel_groups_partition_the_valid_points() {
        let pts = cloud(200, 5);
        let valid: Vec<bool> = (0..200).map(|i| i % 5 != 0).collect();
        let groups = voxel_groups(&pts, &valid, 0.25);
        let mut all: Vec<usize> = groups.iter().flatten().copied().collect();
        all.sort();
        let expected: Vec<usize> = (0..200).filter(|i| valid[*i]).collect();
        assert_eq!(all, expected);
        for g in &groups {
            let key = |i: usize| [0, 1, 2].map(|a| (pts[i][a] / 0.25).floor() as i64);
            assert!(g.iter().all(|&i| key(i) == key(g[0])));
        }
    }
}
