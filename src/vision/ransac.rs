//! 2-D rigid RANSAC on ground points: find the camera position `c` and a small heading
//! correction `theta` with `map_j = c + R(theta) * offset_i` for matched pairs
//! (offset_i: a query feature's ground offset from the camera, map_j: its match's
//! georeferenced position). Two pairs make a hypothesis; the best is refined by least
//! squares on its inliers. Seeded: the same input gives the same answer.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// The verified transform.
#[derive(Debug, Clone, PartialEq)]
pub struct RigidFit {
    /// Camera position (east, north), metres.
    pub position_m: [f64; 2],
    /// Heading correction, radians (positive anticlockwise seen from above).
    pub theta_rad: f64,
    /// Indices of the inlier pairs.
    pub inliers: Vec<usize>,
    /// RMS residual of the inliers, metres.
    pub rms_m: f64,
}

impl RigidFit {
    /// Distance from where the fit puts the query offset `a` (position + R(theta) a) to the
    /// map point `b`, metres.
    pub fn residual_m(&self, a: [f64; 2], b: [f64; 2]) -> f64 {
        residual(self.position_m, self.theta_rad, a, b)
    }
}

/// `p` rotated by `theta` (anticlockwise seen from above).
pub fn rot(theta: f64, p: [f64; 2]) -> [f64; 2] {
    let (s, c) = theta.sin_cos();
    [c * p[0] - s * p[1], s * p[0] + c * p[1]]
}

fn residual(fit_c: [f64; 2], theta: f64, a: [f64; 2], b: [f64; 2]) -> f64 {
    let r = rot(theta, a);
    (fit_c[0] + r[0] - b[0]).hypot(fit_c[1] + r[1] - b[1])
}

/// Least-squares rigid fit (no scale) of `b = c + R a` over the pairs `idx`.
fn refine(pairs: &[([f64; 2], [f64; 2])], idx: &[usize]) -> ([f64; 2], f64) {
    let n = idx.len() as f64;
    let (mut ca, mut cb) = ([0.0; 2], [0.0; 2]);
    for &i in idx {
        let (a, b) = pairs[i];
        for k in 0..2 {
            ca[k] += a[k] / n;
            cb[k] += b[k] / n;
        }
    }
    let (mut dot, mut cross) = (0.0, 0.0);
    for &i in idx {
        let (a, b) = pairs[i];
        let (ax, ay) = (a[0] - ca[0], a[1] - ca[1]);
        let (bx, by) = (b[0] - cb[0], b[1] - cb[1]);
        dot += ax * bx + ay * by;
        cross += ax * by - ay * bx;
    }
    let theta = cross.atan2(dot);
    let r = rot(theta, ca);
    ([cb[0] - r[0], cb[1] - r[1]], theta)
}

/// RANSAC over `pairs` (offset, map point). `None` if fewer than 2 pairs or no hypothesis
/// within `max_theta_rad` has 2 inliers.
pub fn fit_rigid(
    pairs: &[([f64; 2], [f64; 2])],
    inlier_m: f64,
    max_theta_rad: f64,
    iters: usize,
    seed: u64,
) -> Option<RigidFit> {
    let n = pairs.len();
    if n < 2 {
        return None;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut best: Option<(usize, [f64; 2], f64)> = None;
    for _ in 0..iters {
        let i = rng.gen_range(0..n);
        let j = rng.gen_range(0..n);
        if i == j {
            continue;
        }
        let (a1, b1) = pairs[i];
        let (a2, b2) = pairs[j];
        let da = [a2[0] - a1[0], a2[1] - a1[1]];
        let db = [b2[0] - b1[0], b2[1] - b1[1]];
        let la = da[0].hypot(da[1]);
        let lb = db[0].hypot(db[1]);
        // Too close to give a heading, or lengths that no rigid motion maps onto each other.
        if la < 4.0 * inlier_m || (la - lb).abs() > 2.0 * inlier_m {
            continue;
        }
        let theta = crate::vision::geometry::wrap_pi(db[1].atan2(db[0]) - da[1].atan2(da[0]));
        if theta.abs() > max_theta_rad {
            continue;
        }
        let r = rot(theta, a1);
        let c = [b1[0] - r[0], b1[1] - r[1]];
        let count = pairs
            .iter()
            .filter(|(a, b)| residual(c, theta, *a, *b) <= inlier_m)
            .count();
        if best.is_none_or(|(k, _, _)| count > k) {
            best = Some((count, c, theta));
        }
    }
    let (_, mut c, mut theta) = best?;
    let mut inliers = Vec::new();
    for _ in 0..3 {
        inliers = (0..n)
            .filter(|&i| residual(c, theta, pairs[i].0, pairs[i].1) <= inlier_m)
            .collect();
        if inliers.len() < 2 {
            return None;
        }
        (c, theta) = refine(pairs, &inliers);
    }
    inliers.retain(|&i| residual(c, theta, pairs[i].0, pairs[i].1) <= inlier_m);
    if inliers.len() < 2 || theta.abs() > max_theta_rad {
        return None;
    }
    let ss: f64 = inliers
        .iter()
        .map(|&i| residual(c, theta, pairs[i].0, pairs[i].1).powi(2))
        .sum();
    Some(RigidFit {
        position_m: c,
        theta_rad: theta,
        rms_m: (ss / inliers.len() as f64).sqrt(),
        inliers,
    })
}

#[cfg(test)]
mod tests {
    use super::{ChaCha8Rng, fit_rigid, rot};
    use proptest::prelude::{prop_assert, proptest};
    use rand::{Rng, SeedableRng};

    fn scene(
        c: [f64; 2],
        theta: f64,
        n_in: usize,
        n_out: usize,
        seed: u64,
    ) -> Vec<([f64; 2], [f64; 2])> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut v = Vec::new();
        for _ in 0..n_in {
            let a = [rng.gen_range(-40.0..40.0), rng.gen_range(-30.0..30.0)];
            let r = rot(theta, a);
            let noise = [rng.gen_range(-0.1..0.1), rng.gen_range(-0.1..0.1)];
            v.push((a, [c[0] + r[0] + noise[0], c[1] + r[1] + noise[1]]));
        }
        for _ in 0..n_out {
            let a = [rng.gen_range(-40.0..40.0), rng.gen_range(-30.0..30.0)];
            let b = [
                c[0] + rng.gen_range(-60.0..60.0),
                c[1] + rng.gen_range(-60.0..60.0),
            ];
            v.push((a, b));
        }
        v
    }

    proptest! {
        #[test]
        fn finds_the_transform_among_70_percent_outliers(
            cx in -500.0f64..500.0, cy in -500.0f64..500.0, theta in -0.05f64..0.05, seed in 0u64..1000,
        ) {
            let pairs = scene([cx, cy], theta, 30, 70, seed);
            let fit = fit_rigid(&pairs, 1.0, 0.1, 300, seed).unwrap();
            prop_assert!((fit.position_m[0] - cx).hypot(fit.position_m[1] - cy) < 0.2, "{:?}", fit);
            prop_assert!((fit.theta_rad - theta).abs() < 0.01);
            prop_assert!(fit.inliers.len() >= 28);
        }
    }

    #[test]
    fn a_rotation_beyond_the_limit_is_refused() {
        let pairs = scene([10.0, 20.0], 0.5, 40, 0, 3);
        let fit = fit_rigid(&pairs, 1.0, 0.1, 300, 1);
        assert!(fit.as_ref().is_none_or(|f| f.inliers.len() < 5), "{fit:?}");
    }

    #[test]
    fn pure_outliers_give_few_inliers() {
        let pairs = scene([0.0, 0.0], 0.0, 0, 200, 5);
        let fit = fit_rigid(&pairs, 1.0, 0.1, 300, 1);
        assert!(fit.as_ref().is_none_or(|f| f.inliers.len() < 8), "{fit:?}");
    }
}
