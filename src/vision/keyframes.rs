//! The descriptor keyframe map: ORB features of keyframes taken while GPS is good, each
//! feature stored as its georeferenced ground position (ENU, home frame) and its 32-byte
//! descriptor, in an R-tree of keyframe positions.
//!
//! # Selection
//! A frame becomes a keyframe when no stored keyframe of about its scale covers its ground:
//! at one height, when the nearest keyframe's ground centre is farther than
//! `(1 - min_overlap)` x the footprint's short side (the spacing); within the spacing, when
//! every keyframe there has a footprint more than `1 / min_overlap` larger or smaller (a
//! climb or a descent over the same ground: ORB matches poorly across such a scale change).
//! Re-flying mapped ground at the same height adds nothing.
//!
//! # Points off the ground
//! A feature is first projected on the ground plane under the lens (its height above the
//! ground: a rangefinder, the map's learnt ground, else the altitude above home). Roofs,
//! tree crowns and slopes are not on that plane: seen from two places, their flat
//! projections disagree by the baseline x their height / the lens height, and a fix
//! computed on them is off by metres (the hard world of issue 14 gave 57 false fixes over
//! relief alone). So each new keyframe's features are matched (ratio test) with the previous
//! keyframe's when the two overlap, and each match is **triangulated**: with `u` a ray's
//! horizontal offset per metre of drop, both rays `P = C + u (Z - Zp)` (lens at `C`,
//! altitude `Z` above home, GPS and the autopilot's altitude) meet at the point's altitude
//! `Zp` (least squares; refused with too little parallax, rays that miss each other by more
//! than half a metre there, or a point within 3 m of either lens). The point is stored at
//! its true position with `Zp`; the others at their flat projection with the plane's
//! altitude. The relocalization projects a query's feature matched to a point with the
//! point's own drop below the query's lens ([`super::reloc`]).
//!
//! # Memory
//! 44 bytes per feature (2 x f32 ground position, f32 altitude + 32-byte descriptor) plus ~64 bytes per
//! keyframe: 500 features -> 20 KiB per keyframe. At 50 m height the footprint's short side
//! is 75 m and keyframes come every 30 m: ~0.65 MiB per km of path (measured by
//! `scripts/bench-vision`). Beyond `max_keyframes` the map is culled to 90 % of it by a rule
//! that keeps the way home (the ground near home, the newest tenth, and every mapped
//! stretch, thinned evenly: [`KeyframeMap::cull`]), so memory is bounded on any flight
//! length.

use super::VisionError;
use super::camera::CameraModel;
use super::config::MapConfig;
use super::geometry::GroundProjector;
use super::vo::FramePose;
use opencv::core::{KeyPoint, Mat, Point2f, Ptr, Vector};
use opencv::features2d::{ORB, ORB_ScoreType};
use opencv::prelude::*;
use rstar::RTree;
use rstar::primitives::GeomWithData;
use std::collections::BTreeMap;

/// A 256-bit ORB descriptor.
pub type Descriptor = [u8; 32];

/// Hamming distance of two descriptors.
#[inline(always)]
pub fn hamming(a: &Descriptor, b: &Descriptor) -> u32 {
    let mut d = 0;
    for k in 0..4 {
        let x = u64::from_le_bytes(a[8 * k..8 * k + 8].try_into().unwrap_or([0; 8]));
        let y = u64::from_le_bytes(b[8 * k..8 * k + 8].try_into().unwrap_or([0; 8]));
        d += (x ^ y).count_ones();
    }
    d
}

/// The nearest and second-nearest of `candidates` to `q` (Hamming distances, `u32::MAX`
/// where there is none) and the nearest's index: the inner loop of relocalization.
pub fn nearest_two(q: &Descriptor, candidates: &[Descriptor]) -> (u32, u32, usize) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("popcnt") {
        // SAFETY: the CPU has POPCNT (checked just above), the only feature enabled there.
        return unsafe { nearest_two_popcnt(q, candidates) };
    }
    nearest_two_portable(q, candidates)
}

/// x86-64's baseline has no POPCNT: `count_ones` is a dozen instructions per word there,
/// and the matching was half of a relocalization query's time.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "popcnt")]
fn nearest_two_popcnt(q: &Descriptor, candidates: &[Descriptor]) -> (u32, u32, usize) {
    nearest_two_portable(q, candidates)
}

#[inline(always)]
fn nearest_two_portable(q: &Descriptor, candidates: &[Descriptor]) -> (u32, u32, usize) {
    let (mut best, mut second, mut bi) = (u32::MAX, u32::MAX, 0);
    for (j, d) in candidates.iter().enumerate() {
        let h = hamming(q, d);
        if h < best {
            second = best;
            best = h;
            bi = j;
        } else if h < second {
            second = h;
        }
    }
    (best, second, bi)
}

/// Features of one image, projected on the ground.
#[derive(Debug, Clone, Default)]
pub struct GroundFeatures {
    /// Ground offsets (east, north) from the point below the lens, metres.
    pub offsets_m: Vec<[f64; 2]>,
    /// Their descriptors.
    pub descriptors: Vec<Descriptor>,
    /// Their (undistorted) pixels, parallel to `offsets_m`.
    pub pixels_px: Vec<[f64; 2]>,
}

/// ORB detector + ground projection.
pub struct OrbExtractor {
    orb: Ptr<ORB>,
    cam: CameraModel,
    /// Features kept per image.
    features: usize,
}

// The ORB object is only ever used by the thread that owns the extractor.
unsafe impl Send for OrbExtractor {}

impl std::fmt::Debug for OrbExtractor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("OrbExtractor")
    }
}

impl OrbExtractor {
    /// `features` per image.
    pub fn new(features: i32, cam: CameraModel) -> Result<Self, VisionError> {
        // Detect 4x the budget, then keep the strongest per grid cell (see `bucket`).
        let orb = ORB::create(
            4 * features,
            1.2,
            8,
            31,
            0,
            2,
            ORB_ScoreType::HARRIS_SCORE,
            31,
            12,
        )?;
        Ok(Self {
            orb,
            cam,
            features: features as usize,
        })
    }

    /// Keeps at most `features` keypoints spread over a 4 x 3 grid: each cell gets an equal
    /// share (strongest first), and what sparse cells leave goes to the strongest of the
    /// rest. Without it the budget goes to the most textured part of the image (roofs,
    /// road markings), and a query overlapping a keyframe only over plain ground finds
    /// nothing to match there.
    fn bucket(&self, kps: Vector<KeyPoint>) -> Vector<KeyPoint> {
        let (w, h) = (self.cam.cfg.width_px as f32, self.cam.cfg.height_px as f32);
        let (gx, gy) = (4usize, 3usize);
        let mut cells: Vec<Vec<KeyPoint>> = vec![Vec::new(); gx * gy];
        for k in kps.iter() {
            let p = k.pt();
            let cx = ((p.x / w * gx as f32) as usize).min(gx - 1);
            let cy = ((p.y / h * gy as f32) as usize).min(gy - 1);
            cells[cy * gx + cx].push(k);
        }
        let share = self.features / (gx * gy);
        let mut kept = Vec::new();
        let mut rest = Vec::new();
        for mut c in cells {
            c.sort_by(|a, b| b.response().total_cmp(&a.response()));
            let n = share.min(c.len());
            rest.extend(c.drain(n..));
            kept.extend(c);
        }
        rest.sort_by(|a, b| b.response().total_cmp(&a.response()));
        let more = self.features.saturating_sub(kept.len());
        kept.extend(rest.into_iter().take(more));
        kept.into_iter().collect()
    }

    /// The camera model.
    pub fn camera(&self) -> &CameraModel {
        &self.cam
    }

    /// Detects, describes and projects on the ground (features whose ray misses the ground
    /// are dropped).
    pub fn extract(
        &mut self,
        image: &Mat,
        pose: &FramePose,
    ) -> Result<GroundFeatures, VisionError> {
        self.cam.check_frame(image)?;
        let mut all: Vector<KeyPoint> = Vector::new();
        self.orb
            .detect(image, &mut all, &opencv::core::no_array())?;
        let mut kps = self.bucket(all);
        let mut desc = Mat::default();
        self.orb.compute(image, &mut kps, &mut desc)?;
        let pts: Vector<Point2f> = kps.iter().map(|k| k.pt()).collect();
        let und = self.cam.undistort(&pts)?;
        let proj = GroundProjector::new(&self.cam.cfg, pose.attitude, pose.height_m);
        let mut out = GroundFeatures::default();
        for (i, u) in und.iter().enumerate() {
            let Some(g) = proj.ground_offset(u[0], u[1]) else {
                continue;
            };
            let row = desc.at_row::<u8>(i as i32)?;
            let mut d = [0u8; 32];
            d.copy_from_slice(&row[..32]);
            out.offsets_m.push(g);
            out.descriptors.push(d);
            out.pixels_px.push(*u);
        }
        Ok(out)
    }
}

/// One stored keyframe.
#[derive(Debug, Clone, PartialEq)]
pub struct MapKeyframe {
    /// Sequential id.
    pub id: u32,
    /// Frame time, microseconds on the autopilot clock.
    pub t_us: u64,
    /// Camera position (east, north) when taken, home frame, metres.
    pub camera_m: [f64; 2],
    /// Where the optical axis met the ground, metres.
    pub ground_center_m: [f64; 2],
    /// Footprint short side, metres.
    pub footprint_m: f32,
    /// Georeferenced feature positions (east, north), metres, f32 (mm resolution within
    /// 16 km of home).
    pub points_m: Vec<[f32; 2]>,
    /// Descriptors, parallel to `points_m`.
    pub descriptors: Vec<Descriptor>,
    /// Lens altitude above home when taken, metres (NaN: unknown, a map of the first file
    /// format).
    pub camera_alt_m: f32,
    /// Lens height above the ground plane the points were first projected on, metres
    /// (NaN: unknown).
    pub height_m: f32,
    /// Altitude above home of each point, metres, parallel to `points_m`: triangulated
    /// against the previous keyframe where both saw it, else the ground plane's
    /// (`camera_alt_m - height_m`); NaN: unknown (the relocalization then projects the
    /// query on its own ground plane, as over flat ground). See "Points off the ground".
    pub point_alt_m: Vec<f32>,
}

impl MapKeyframe {
    /// Bytes this keyframe holds.
    pub fn bytes(&self) -> usize {
        std::mem::size_of::<Self>() + self.points_m.len() * (8 + 4 + 32)
    }
}

/// Triangulation of a new keyframe's points against the previous keyframe (see "Points off
/// the ground" in the module documentation): the Lowe ratio and Hamming bound of a match
/// among the geometrically possible ones, the smallest parallax (difference of the two
/// rays' horizontal offsets per metre of drop), the largest miss of the two rays at the
/// solved altitude (metres), the nearest a point may be below either lens and the farthest
/// below the new keyframe's ground plane (metres).
const TRI_RATIO: f64 = 0.8;
const TRI_MAX_HAMMING: u32 = 80;
const TRI_MIN_PARALLAX: f64 = 0.08;
const TRI_MAX_MISS_M: f64 = 0.5;
const TRI_MIN_DROP_M: f64 = 3.0;
const TRI_MAX_BELOW_PLANE_M: f64 = 35.0;
/// A point triangulated within this of its keyframe's ground plane stays on the plane
/// (metres): over flat ground the triangulation's noise would only add to the fix's.
const TRI_MIN_OFF_PLANE_M: f64 = 1.0;

/// One ray of a keyframe: lens position and altitude, horizontal offset per metre of drop.
#[derive(Clone, Copy)]
struct Ray {
    c: [f64; 2],
    z: f64,
    u: [f64; 2],
}

/// Where two rays come closest in altitude (least squares): the point's altitude, its
/// horizontal position and how far apart the rays are there; `None` with too little
/// parallax or a point too close below either lens.
fn intersect(a: &Ray, b: &Ray) -> Option<([f64; 2], f64, f64)> {
    let du = [b.u[0] - a.u[0], b.u[1] - a.u[1]];
    let du2 = du[0] * du[0] + du[1] * du[1];
    if du2 < TRI_MIN_PARALLAX * TRI_MIN_PARALLAX {
        return None;
    }
    // P = C + u (Z - Zp) on both: (u_b - u_a) Zp = (C_b + u_b Z_b) - (C_a + u_a Z_a).
    let k = [
        b.c[0] + b.u[0] * b.z - a.c[0] - a.u[0] * a.z,
        b.c[1] + b.u[1] * b.z - a.c[1] - a.u[1] * a.z,
    ];
    let zp = (du[0] * k[0] + du[1] * k[1]) / du2;
    if !(a.z - zp > TRI_MIN_DROP_M && b.z - zp > TRI_MIN_DROP_M) {
        return None;
    }
    let pa = [a.c[0] + a.u[0] * (a.z - zp), a.c[1] + a.u[1] * (a.z - zp)];
    let pb = [b.c[0] + b.u[0] * (b.z - zp), b.c[1] + b.u[1] * (b.z - zp)];
    let miss = (pa[0] - pb[0]).hypot(pa[1] - pb[1]);
    miss.is_finite()
        .then(|| ([0.5 * (pa[0] + pb[0]), 0.5 * (pa[1] + pb[1])], zp, miss))
}

/// The new keyframe's points (ground offsets `offsets` from a lens at `camera_m`, altitude
/// `alt_m`, projected at `height_m` below it) triangulated against the previous keyframe's:
/// guided matching (only the previous points whose ray meets this one within
/// `TRI_MAX_MISS_M`, at a plausible altitude, are candidates; the best by Hamming distance
/// is taken if it passes the ratio test among them), then the rays' meeting point. `None`
/// for a point without a match.
fn triangulate(
    prev: &MapKeyframe,
    camera_m: [f64; 2],
    alt_m: f64,
    height_m: f64,
    f: &GroundFeatures,
) -> Vec<Option<([f64; 2], f64)>> {
    let z1 = f64::from(prev.camera_alt_m);
    let rays: Vec<Option<Ray>> = prev
        .points_m
        .iter()
        .zip(&prev.point_alt_m)
        .map(|(p, &zp)| {
            let drop = z1 - f64::from(zp);
            (drop > TRI_MIN_DROP_M).then(|| Ray {
                c: prev.camera_m,
                z: z1,
                u: [
                    (f64::from(p[0]) - prev.camera_m[0]) / drop,
                    (f64::from(p[1]) - prev.camera_m[1]) / drop,
                ],
            })
        })
        .collect();
    let floor = alt_m - height_m - TRI_MAX_BELOW_PLANE_M;
    f.offsets_m
        .iter()
        .zip(&f.descriptors)
        .map(|(o, d)| {
            let ray = Ray {
                c: camera_m,
                z: alt_m,
                u: [o[0] / height_m, o[1] / height_m],
            };
            let (mut best, mut second) = ((u32::MAX, None), u32::MAX);
            for (r, pd) in rays.iter().zip(&prev.descriptors) {
                let Some(r) = r else { continue };
                let Some(hit) = intersect(r, &ray).filter(|h| h.2 <= TRI_MAX_MISS_M && h.1 > floor)
                else {
                    continue;
                };
                let h = hamming(d, pd);
                if h < best.0 {
                    second = best.0;
                    best = (h, Some(hit));
                } else if h < second {
                    second = h;
                }
            }
            let (h, hit) = best;
            (h <= TRI_MAX_HAMMING && f64::from(h) < TRI_RATIO * f64::from(second))
                .then_some(hit)
                .flatten()
                .filter(|&(_, zp, _)| (zp - (alt_m - height_m)).abs() >= TRI_MIN_OFF_PLANE_M)
                .map(|(xy, zp, _)| (xy, zp))
        })
        .collect()
}

type Indexed = GeomWithData<[f64; 2], u32>;

/// The map.
#[derive(Debug)]
pub struct KeyframeMap {
    cfg: MapConfig,
    keyframes: BTreeMap<u32, MapKeyframe>,
    index: RTree<Indexed>,
    next_id: u32,
    /// Keyframes culled so far to respect `max_keyframes` ([`Self::cull`]).
    pub culled: usize,
    /// Keyframes whose points were triangulated after they were made ([`Self::take_refined`]).
    refined: Vec<u32>,
}

impl KeyframeMap {
    /// An empty map.
    pub fn new(cfg: MapConfig) -> Self {
        Self {
            cfg,
            keyframes: BTreeMap::new(),
            index: RTree::new(),
            next_id: 0,
            culled: 0,
            refined: Vec::new(),
        }
    }

    /// Keyframes stored.
    pub fn len(&self) -> usize {
        self.keyframes.len()
    }

    /// Whether it is empty.
    pub fn is_empty(&self) -> bool {
        self.keyframes.is_empty()
    }

    /// Bytes held by the keyframes (features and descriptors; the R-tree adds ~40 bytes
    /// per keyframe).
    pub fn bytes(&self) -> usize {
        self.keyframes
            .values()
            .map(MapKeyframe::bytes)
            .sum::<usize>()
            + self.index.size() * 40
    }

    /// A keyframe by id.
    pub fn get(&self, id: u32) -> Option<&MapKeyframe> {
        self.keyframes.get(&id)
    }

    /// All keyframes, oldest first.
    pub fn iter(&self) -> impl Iterator<Item = &MapKeyframe> {
        self.keyframes.values()
    }

    /// Keyframes whose ground centre is within `radius_m` of `p`, nearest first.
    pub fn near(&self, p: [f64; 2], radius_m: f64) -> Vec<&MapKeyframe> {
        let r2 = radius_m * radius_m;
        self.index
            .nearest_neighbor_iter_with_distance_2(&p)
            .take_while(|(_, d2)| *d2 <= r2)
            .filter_map(|(g, _)| self.keyframes.get(&g.data))
            .collect()
    }

    /// Whether a frame whose ground centre is `center` and footprint short side is
    /// `footprint_m` would be a keyframe (module doc, "Selection").
    ///
    /// Scale is asked only within the spacing: a rule by the overlap of footprints of any
    /// size (2026-12-25) also mapped the climb over home, but over relief, where the
    /// footprint follows the ground, it made keyframes 1.5x denser and the hard bench's
    /// recall fell from 53 % to 37 % with 2 false fixes; this rule gave back 53 % and 1,
    /// the climb still mapped at three scales (docs/vision.md, "Keyframe map").
    pub fn wants(&self, center: [f64; 2], footprint_m: f64) -> bool {
        let Some(nearest) = self.index.nearest_neighbor(&center) else {
            return true;
        };
        let spacing_m = (1.0 - self.cfg.min_overlap) * footprint_m;
        let d = |g: [f64; 2]| (g[0] - center[0]).hypot(g[1] - center[1]);
        if d(*nearest.geom()) > spacing_m {
            return true;
        }
        let max_scale = 1.0 / self.cfg.min_overlap;
        !self.near(center, spacing_m).iter().any(|k| {
            let scale = f64::from(k.footprint_m) / footprint_m;
            (1.0 / max_scale..=max_scale).contains(&scale)
        })
    }

    /// Offers a frame taken while GPS is good, at camera position `camera_m` (home frame).
    /// Returns the new keyframe's id if the frame was taken.
    pub fn offer(
        &mut self,
        orb: &mut OrbExtractor,
        image: &Mat,
        pose: &FramePose,
        camera_m: [f64; 2],
    ) -> Result<Option<u32>, VisionError> {
        if pose.height_m.is_nan() || pose.height_m < self.cfg.min_height_m {
            return Ok(None); // too low (the take-off climb), or no height
        }
        let cam = orb.camera().cfg.clone();
        let proj = GroundProjector::new(&cam, pose.attitude, pose.height_m);
        let Some(c) = proj.center_offset() else {
            return Ok(None);
        };
        let center = [camera_m[0] + c[0], camera_m[1] + c[1]];
        let footprint = proj.footprint_width_m(cam.width_px.min(cam.height_px));
        if !self.wants(center, footprint) {
            return Ok(None);
        }
        let f = orb.extract(image, pose)?;
        if f.offsets_m.len() < 30 {
            // Featureless ground (water, haze) is not worth a keyframe.
            return Ok(None);
        }
        let id = self.next_id;
        self.next_id += 1;
        // The previous keyframe, if it overlaps this one and knows its altitudes: the
        // points both saw are triangulated, the others stay on this keyframe's ground plane.
        let prev = id
            .checked_sub(1)
            .and_then(|p| self.keyframes.get(&p))
            .filter(|p| {
                let d = (p.ground_center_m[0] - center[0]).hypot(p.ground_center_m[1] - center[1]);
                p.camera_alt_m.is_finite()
                    && pose.alt_m.is_finite()
                    && d < 0.8 * footprint.min(f64::from(p.footprint_m))
            });
        let plane_alt_m = pose.alt_m - pose.height_m;
        let tri = prev.map(|p| triangulate(p, camera_m, pose.alt_m, pose.height_m, &f));
        let (mut points_m, mut point_alt_m) = (Vec::new(), Vec::new());
        for (i, o) in f.offsets_m.iter().enumerate() {
            let (xy, alt) = tri
                .as_ref()
                .and_then(|t| t[i])
                .unwrap_or(([camera_m[0] + o[0], camera_m[1] + o[1]], plane_alt_m));
            points_m.push([xy[0] as f32, xy[1] as f32]);
            point_alt_m.push(alt as f32);
        }
        let kf = MapKeyframe {
            id,
            t_us: pose.t_us,
            camera_m,
            ground_center_m: center,
            footprint_m: footprint as f32,
            points_m,
            descriptors: f.descriptors,
            camera_alt_m: pose.alt_m as f32,
            height_m: pose.height_m as f32,
            point_alt_m,
        };
        // And the other way: the previous keyframe's points still on its ground plane (all
        // of them for the first keyframe of a leg) triangulated against this one.
        let back = prev.map(|p| {
            let plane = p.camera_alt_m - p.height_m;
            let flat: Vec<usize> = (0..p.points_m.len())
                .filter(|&i| (p.point_alt_m[i] - plane).abs() <= 1e-3)
                .collect();
            let g = GroundFeatures {
                offsets_m: flat
                    .iter()
                    .map(|&i| {
                        [
                            f64::from(p.points_m[i][0]) - p.camera_m[0],
                            f64::from(p.points_m[i][1]) - p.camera_m[1],
                        ]
                    })
                    .collect(),
                descriptors: flat.iter().map(|&i| p.descriptors[i]).collect(),
                pixels_px: Vec::new(),
            };
            let t = triangulate(
                &kf,
                p.camera_m,
                f64::from(p.camera_alt_m),
                f64::from(p.height_m),
                &g,
            );
            (p.id, flat, t)
        });
        if let Some((pid, flat, t)) = back
            && let Some(p) = self.keyframes.get_mut(&pid)
        {
            let mut changed = false;
            for (i, hit) in flat.into_iter().zip(t) {
                if let Some((xy, alt)) = hit {
                    p.points_m[i] = [xy[0] as f32, xy[1] as f32];
                    p.point_alt_m[i] = alt as f32;
                    changed = true;
                }
            }
            if changed {
                self.refined.push(pid);
            }
        }
        self.insert(kf);
        Ok(Some(id))
    }

    /// Keyframes changed since the last call (points triangulated after they were stored:
    /// the caller stores them again). Each `offer` adds at most one id; a caller that keeps
    /// no file drains it anyway, or it grows by one id per keyframe.
    pub fn take_refined(&mut self) -> Vec<u32> {
        std::mem::take(&mut self.refined)
    }

    /// Inserts a keyframe; beyond `max_keyframes` the map is culled to 90 % of it by
    /// [`Self::cull`].
    /// A keyframe with an id already in the map replaces it (a keyframe georeferenced again
    /// is appended to the file again: the last record of an id wins on load).
    pub fn insert(&mut self, kf: MapKeyframe) {
        self.next_id = self.next_id.max(kf.id.saturating_add(1));
        if let Some(old) = self.keyframes.get(&kf.id) {
            self.index
                .remove(&GeomWithData::new(old.ground_center_m, old.id));
        }
        self.index
            .insert(GeomWithData::new(kf.ground_center_m, kf.id));
        self.keyframes.insert(kf.id, kf);
        let max = self.cfg.max_keyframes.max(1);
        if self.keyframes.len() > max {
            self.cull(max - max / 10);
        }
    }

    /// Turns keyframe `id`'s georeference by `rot_rad` (counter-clockwise, east towards
    /// north) about its camera position: the heading it was made with was off by that much
    /// ([`super::heading`]). Returns the keyframe as it is now.
    pub fn rotate(&mut self, id: u32, rot_rad: f64) -> Option<&MapKeyframe> {
        if !rot_rad.is_finite() {
            return None;
        }
        let mut kf = self.keyframes.remove(&id)?;
        self.index
            .remove(&GeomWithData::new(kf.ground_center_m, kf.id));
        let (s, c) = rot_rad.sin_cos();
        let [cx, cy] = kf.camera_m;
        let turn = |x: f64, y: f64| {
            let (dx, dy) = (x - cx, y - cy);
            [cx + c * dx - s * dy, cy + s * dx + c * dy]
        };
        kf.ground_center_m = turn(kf.ground_center_m[0], kf.ground_center_m[1]);
        for p in &mut kf.points_m {
            let [x, y] = turn(f64::from(p[0]), f64::from(p[1]));
            *p = [x as f32, y as f32];
        }
        self.index
            .insert(GeomWithData::new(kf.ground_center_m, kf.id));
        self.keyframes.insert(id, kf);
        self.keyframes.get(&id)
    }

    /// Removes keyframes until `target` are left, keeping the way home.
    ///
    /// Protected: the ground near home (centre within [`HOME_KEEP_M`] or two footprints of
    /// home, the origin of the home frame), where every homing ends, and the newest tenth of
    /// the map (the ground just flown, where a homing starts). Among the rest the most
    /// redundant go first: a pass ranks keyframes by the gap their removal would open (the
    /// distances to their two nearest: re-flown ground first, then the denser stretches of
    /// the path) and removes them in that order, never two neighbours in one pass, so the
    /// path is thinned evenly (every other keyframe of a stretch) instead of cut: what is left still covers every mapped stretch, with
    /// wider spacing. Only when nothing unprotected is left are the protections dropped
    /// (the oldest of the newest tenth first, then the ground near home), so the bound
    /// always holds.
    fn cull(&mut self, target: usize) {
        let recent_from = {
            let recent = self.cfg.max_keyframes / 10;
            self.keyframes
                .keys()
                .rev()
                .nth(recent.saturating_sub(1))
                .copied()
                .unwrap_or(0)
        };
        while self.keyframes.len() > target {
            let excess = self.keyframes.len() - target;
            let removed = self.thinning_pass(excess, recent_from);
            if removed == 0 {
                // Everything left is protected: the oldest of what is not near home, else
                // the oldest.
                let victim = self
                    .keyframes
                    .values()
                    .find(|k| !near_home(k))
                    .or_else(|| self.keyframes.values().next())
                    .map(|k| k.id);
                match victim {
                    Some(id) => self.remove(id),
                    None => break,
                }
            }
        }
    }

    /// One thinning pass over the unprotected keyframes (ids below `recent_from`, not near
    /// home): removes up to `excess`, most redundant first. Returns how many it removed.
    fn thinning_pass(&mut self, excess: usize, recent_from: u32) -> usize {
        let mut ranked: Vec<(f64, f64, u32, [f64; 2])> = self
            .keyframes
            .values()
            .filter(|k| k.id < recent_from && !near_home(k))
            .map(|k| {
                // The gap its removal opens, on a path: the distances to its two nearest.
                let mut near = self
                    .index
                    .nearest_neighbor_iter_with_distance_2(&k.ground_center_m)
                    .filter(|(g, _)| g.data != k.id)
                    .map(|(_, d2)| d2.sqrt());
                let d1 = near.next().unwrap_or(f64::INFINITY);
                let d2 = near.next().unwrap_or(f64::INFINITY);
                (d1 + d2, d1, k.id, k.ground_center_m)
            })
            .collect();
        ranked.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.2.cmp(&b.2)));
        // Keyframes next to one removed in this pass stay (until the next pass): the
        // neighbours on both sides of a path, so no two in a row go.
        let mut kept = std::collections::HashSet::new();
        let mut removed = 0;
        for (_, d1, id, at) in ranked {
            if removed == excess {
                break;
            }
            if kept.contains(&id) {
                continue;
            }
            self.remove(id);
            removed += 1;
            if d1.is_finite() {
                let r2 = 2.25 * d1 * d1 + 1e-6;
                kept.extend(
                    self.index
                        .nearest_neighbor_iter_with_distance_2(&at)
                        .take_while(|(_, e2)| *e2 <= r2)
                        .map(|(g, _)| g.data),
                );
            }
        }
        removed
    }

    fn remove(&mut self, id: u32) {
        if let Some(old) = self.keyframes.remove(&id) {
            self.index
                .remove(&GeomWithData::new(old.ground_center_m, old.id));
            self.culled += 1;
        }
    }
}

/// Keyframes whose ground centre is this close to home (or two of their footprints) are
/// kept by the culling while anything else can go.
pub const HOME_KEEP_M: f64 = 150.0;

fn near_home(k: &MapKeyframe) -> bool {
    let r = HOME_KEEP_M.max(2.0 * f64::from(k.footprint_m));
    k.ground_center_m[0].hypot(k.ground_center_m[1]) <= r
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A descriptor unique to `i` (far from every other in Hamming distance).
    fn unique_descriptor(i: usize) -> Descriptor {
        let mut x = (i as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        std::array::from_fn(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x as u8
        })
    }

    /// A keyframe's flat projection of 3-D points (east, north, altitude above home) seen
    /// from a lens at `c` (altitude `z`) onto its ground plane `height` below.
    fn flat_offsets(c: [f64; 2], z: f64, height: f64, pts: &[[f64; 3]]) -> Vec<[f64; 2]> {
        pts.iter()
            .map(|p| {
                let k = height / (z - p[2]);
                [(p[0] - c[0]) * k, (p[1] - c[1]) * k]
            })
            .collect()
    }

    #[test]
    fn points_off_the_ground_are_triangulated_to_their_place_and_altitude() {
        // Ground on a slope, a roof 10 m up, a valley 15 m down, seen from two lenses 40 m
        // apart at 80 m above home, whose ground planes are 5 m and 2 m above home.
        let pts: Vec<[f64; 3]> = vec![
            [10.0, 5.0, 5.0],
            [-20.0, 12.0, 3.5],
            [25.0, -8.0, 15.0],
            [0.0, 30.0, -10.0],
            [-5.0, -25.0, 8.0],
        ];
        let (c1, c2) = ([-20.0, 0.0], [20.0, 0.0]);
        let (z1, z2, h1, h2) = (80.0, 80.5, 75.0, 78.5);
        let o1 = flat_offsets(c1, z1, h1, &pts);
        let prev = MapKeyframe {
            id: 0,
            t_us: 0,
            camera_m: c1,
            ground_center_m: c1,
            footprint_m: 110.0,
            points_m: o1
                .iter()
                .map(|o| [(c1[0] + o[0]) as f32, (c1[1] + o[1]) as f32])
                .collect(),
            descriptors: (0..pts.len()).map(unique_descriptor).collect(),
            camera_alt_m: z1 as f32,
            height_m: h1 as f32,
            point_alt_m: vec![(z1 - h1) as f32; pts.len()],
        };
        let new = GroundFeatures {
            offsets_m: flat_offsets(c2, z2, h2, &pts),
            descriptors: (0..pts.len()).map(unique_descriptor).collect(),
            pixels_px: Vec::new(),
        };
        let tri = triangulate(&prev, c2, z2, h2, &new);
        for (p, t) in pts.iter().zip(&tri) {
            let (xy, alt) = t.expect("triangulated");
            // f32 storage of the previous keyframe's points: millimetres
            assert!(
                (xy[0] - p[0]).abs() < 0.02 && (xy[1] - p[1]).abs() < 0.02,
                "{xy:?} vs {p:?}"
            );
            assert!((alt - p[2]).abs() < 0.05, "{alt} vs {}", p[2]);
        }
        // A descriptor seen nowhere else is not matched; nor is a point whose ray misses
        // every ray of the previous keyframe (the same descriptor, moved 5 m aside).
        let mut odd = new.clone();
        odd.descriptors[0] = unique_descriptor(99);
        odd.offsets_m[1][1] += 5.0;
        let t = triangulate(&prev, c2, z2, h2, &odd);
        assert!(t[0].is_none() && t[1].is_none() && t[2].is_some());
        // Without parallax (the same lens position) nothing is triangulated.
        let same = GroundFeatures {
            offsets_m: o1.clone(),
            ..new.clone()
        };
        assert!(
            triangulate(&prev, c1, z1, h1, &same)
                .iter()
                .all(Option::is_none)
        );
    }

    /// A camera-sized checkerboard of `rows_px` x `cols_px` squares.
    fn checkerboard(cam: &crate::vision::config::CameraConfig, rows_px: i32, cols_px: i32) -> Mat {
        use opencv::core::{CV_8UC1, Scalar};
        let (w, h) = (cam.width_px as i32, cam.height_px as i32);
        let mut img =
            Mat::new_rows_cols_with_default(h, w, CV_8UC1, Scalar::all(0.0)).expect("mat");
        for r in 0..h {
            for c in 0..w {
                if ((r / rows_px) + (c / cols_px)) % 2 == 0 {
                    *img.at_2d_mut::<u8>(r, c).expect("px") = 255;
                }
            }
        }
        img
    }

    fn kf(id: u32, x: f64) -> MapKeyframe {
        MapKeyframe {
            id,
            t_us: u64::from(id),
            camera_m: [x, 0.0],
            ground_center_m: [x, 0.0],
            footprint_m: 75.0,
            points_m: vec![[x as f32, 0.0]; 10],
            descriptors: vec![[0; 32]; 10],
            camera_alt_m: 50.0,
            height_m: 50.0,
            point_alt_m: vec![0.0; 10],
        }
    }

    #[test]
    fn no_keyframe_below_the_minimum_height_or_without_one() {
        use crate::vision::camera::CameraModel;
        use crate::vision::config::CameraConfig;
        use crate::vision::geometry::AttitudeRad;
        let cam_cfg = CameraConfig::sitl_default();
        let cam = CameraModel::new(&cam_cfg).expect("camera");
        let mut orb = OrbExtractor::new(500, cam).expect("orb");
        // Textured enough: a checkerboard of 16 px squares.
        let img = checkerboard(&cam_cfg, 16, 16);
        let mut m = KeyframeMap::new(MapConfig::default());
        let pose = |height_m: f64| FramePose {
            t_us: 1,
            attitude: AttitudeRad::default(),
            height_m,
            alt_m: height_m,
        };
        for low in [0.5, 2.9, f64::NAN] {
            assert_eq!(
                m.offer(&mut orb, &img, &pose(low), [0.0, 0.0])
                    .expect("offer"),
                None,
                "{low}"
            );
        }
        // From 3 m up (the climb out of home), and again at a scale 1/min_overlap apart.
        for high in [3.0, 30.0] {
            assert!(
                m.offer(&mut orb, &img, &pose(high), [0.0, 0.0])
                    .expect("offer")
                    .is_some(),
                "{high}"
            );
        }
    }

    #[test]
    fn a_keyframe_made_with_a_wrong_yaw_turned_by_the_error_matches_one_made_with_the_right_yaw() {
        use crate::vision::camera::CameraModel;
        use crate::vision::config::CameraConfig;
        use crate::vision::geometry::AttitudeRad;
        let cam_cfg = CameraConfig::sitl_default();
        let mut orb =
            OrbExtractor::new(500, CameraModel::new(&cam_cfg).expect("camera")).expect("orb");
        let img = checkerboard(&cam_cfg, 13, 19);
        // As on PX4 SIH: nose 23 deg down (the camera looks back), true yaw 7.4 deg, the
        // autopilot's 9.3 deg less.
        let pose = |yaw_deg: f64| FramePose {
            t_us: 1,
            attitude: AttitudeRad {
                roll: -4f64.to_radians(),
                pitch: -23f64.to_radians(),
                yaw: yaw_deg.to_radians(),
            },
            height_m: 30.0,
            alt_m: 30.0,
        };
        let camera_m = [0.7, 30.6];
        let mut right = KeyframeMap::new(MapConfig::default());
        let mut wrong = KeyframeMap::new(MapConfig::default());
        let r = right
            .offer(&mut orb, &img, &pose(7.4), camera_m)
            .expect("offer")
            .expect("keyframe");
        let id = wrong
            .offer(&mut orb, &img, &pose(7.4 - 9.3), camera_m)
            .expect("offer")
            .expect("keyframe");
        let worst = |a: &MapKeyframe, b: &MapKeyframe| {
            assert_eq!(a.points_m.len(), b.points_m.len());
            a.points_m
                .iter()
                .zip(&b.points_m)
                .map(|(p, q)| f64::from(p[0] - q[0]).hypot(f64::from(p[1] - q[1])))
                .fold(0.0, f64::max)
        };
        let truth = right.get(r).expect("kf").clone();
        let before = worst(&truth, wrong.get(id).expect("kf"));
        assert!(
            before > 4.0,
            "a 9 deg yaw error moves far ground by {before} m"
        );
        // Counter-clockwise by the correction the heading calibration learns: -9.3 deg.
        let turned = wrong.rotate(id, -9.3f64.to_radians()).expect("kf").clone();
        let after = worst(&truth, &turned);
        assert!(after < 0.05, "{after} m");
        let c = (turned.ground_center_m[0] - truth.ground_center_m[0])
            .hypot(turned.ground_center_m[1] - truth.ground_center_m[1]);
        assert!(c < 0.05, "{c}");
        // The index follows the turned keyframe; inserting an id again replaces it.
        assert_eq!(wrong.index.size(), 1);
        wrong.insert(turned.clone());
        assert_eq!((wrong.len(), wrong.index.size()), (1, 1));
        assert_eq!(wrong.get(id), Some(&turned));
        assert!(wrong.rotate(id, f64::NAN).is_none());
    }

    #[test]
    fn hamming_counts_bits() {
        let a = [0u8; 32];
        let mut b = [0u8; 32];
        b[0] = 0b1011;
        b[31] = 0x80;
        assert_eq!(hamming(&a, &b), 4);
        assert_eq!(hamming(&b, &b), 0);
        let mut c = [0u8; 32];
        c[5] = 0b1;
        assert_eq!(nearest_two(&a, &[b, c, a]), (0, 1, 2));
        assert_eq!(nearest_two(&a, &[b]), (4, u32::MAX, 0));
        assert_eq!(nearest_two(&a, &[]), (u32::MAX, u32::MAX, 0));
    }

    #[test]
    fn selection_by_spacing_scale_and_index() {
        let mut m = KeyframeMap::new(MapConfig::default());
        assert!(m.wants([0.0, 0.0], 75.0));
        m.insert(kf(0, 0.0));
        // 40 % of 75 m = 30 m.
        assert!(!m.wants([29.0, 0.0], 75.0));
        assert!(m.wants([31.0, 0.0], 75.0));
        // Over the same ground, higher or lower by more than 1 / 0.6 in footprint.
        assert!(!m.wants([0.0, 0.0], 120.0));
        assert!(m.wants([0.0, 0.0], 130.0));
        assert!(!m.wants([0.0, 0.0], 46.0));
        assert!(m.wants([0.0, 0.0], 44.0));
        // Over relief the footprint follows the ground: 20 % larger 29 m on is the same
        // scale within the spacing (36 m), not a keyframe (by overlap of footprints it was:
        // (82.5 - 29) / 90 < 0.6, and the map grew 1.5x denser over hills).
        assert!(!m.wants([29.0, 0.0], 90.0));
        // A keyframe of another scale does not cover the ground for this one.
        let mut high = KeyframeMap::new(MapConfig::default());
        high.insert(MapKeyframe {
            footprint_m: 130.0,
            ..kf(0, 0.0)
        });
        assert!(high.wants([10.0, 0.0], 75.0));
        assert!(!high.wants([10.0, 0.0], 110.0));
        for i in 1..15 {
            m.insert(kf(i, 30.0 * f64::from(i)));
        }
        let near: Vec<u32> = m.near([301.0, 1.0], 35.0).iter().map(|k| k.id).collect();
        assert_eq!(near, vec![10, 11, 9]);
    }

    fn kf_at(id: u32, p: [f64; 2]) -> MapKeyframe {
        MapKeyframe {
            ground_center_m: p,
            camera_m: p,
            ..kf(id, 0.0)
        }
    }

    /// Largest gap between consecutive kept keyframes along a straight path on x.
    fn largest_gap_m(m: &KeyframeMap) -> f64 {
        let mut xs: Vec<f64> = m.iter().map(|k| k.ground_center_m[0]).collect();
        xs.sort_by(f64::total_cmp);
        xs.windows(2).map(|w| w[1] - w[0]).fold(0.0, f64::max)
    }

    #[test]
    fn culling_keeps_home_and_thins_the_path_evenly() {
        // 1,000 keyframes every 30 m straight out from home (30 km), 200 kept. The oldest-first
        // rule kept only the last 6 km: nothing near home, the way home gone.
        let mut m = KeyframeMap::new(MapConfig {
            max_keyframes: 200,
            ..MapConfig::default()
        });
        for i in 0..1000 {
            m.insert(kf(i, 30.0 * f64::from(i)));
            assert!(m.len() <= 200);
        }
        assert_eq!(m.culled, 1000 - m.len());
        // Home: every keyframe within 150 m kept.
        assert_eq!(m.near([0.0, 0.0], 150.0).len(), 6);
        // The newest 20 kept as flown.
        assert!((980..1000).all(|id| m.get(id).is_some()));
        // The whole path still covered, evenly: 30 km over ~180 keyframes is ~170 m; no gap
        // wider than twice that (measured: 240 m on the oldest stretch, 30 m on the newest).
        let first = m
            .iter()
            .map(|k| k.ground_center_m[0])
            .fold(f64::MAX, f64::min);
        assert_eq!(first, 0.0);
        let gap = largest_gap_m(&m);
        assert!(
            gap <= 2.0 * 30_000.0 / m.len() as f64,
            "gap {gap} m with {} keyframes",
            m.len()
        );
        // Removed ones are gone from the index too.
        assert_eq!(m.index.size(), m.len());
    }

    #[test]
    fn culling_removes_re_flown_ground_first() {
        // A 3 km line flown out (ids 0-99) and back 5 m beside it (100-199); at the 200th
        // keyframe the map is culled to 180: the 20 removed are one of a pair each, so the
        // line stays covered all along.
        let mut m = KeyframeMap::new(MapConfig {
            max_keyframes: 199,
            ..MapConfig::default()
        });
        for i in 0..100 {
            m.insert(kf_at(i, [500.0 + 30.0 * f64::from(i), 0.0]));
        }
        for i in 0..100 {
            m.insert(kf_at(100 + i, [500.0 + 30.0 * f64::from(99 - i), 5.0]));
        }
        assert_eq!(m.len(), 180);
        // Every 30 m stretch of the line still has a keyframe on one side or the other.
        for i in 0..100 {
            let x = 500.0 + 30.0 * f64::from(i);
            assert!(
                !m.near([x, 2.5], 3.0).is_empty(),
                "no keyframe left at x = {x} m"
            );
        }
    }

    #[test]
    fn the_bound_holds_when_everything_is_protected() {
        // Every keyframe near home: the oldest go.
        let mut m = KeyframeMap::new(MapConfig {
            max_keyframes: 10,
            ..MapConfig::default()
        });
        for i in 0..50 {
            m.insert(kf_at(i, [f64::from(i % 7), 0.0]));
            assert!(m.len() <= 10);
        }
        assert!(m.get(49).is_some());
    }
}
