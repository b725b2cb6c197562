//! The descriptor keyframe map: ORB features of keyframes taken while GPS is good, each
//! feature stored as its georeferenced ground position (ENU, home frame) and its 32-byte
//! descriptor, in an R-tree of keyframe positions.
//!
//! # Selection
//! A frame becomes a keyframe when the nearest existing keyframe's ground centre is farther
//! than `(1 - min_overlap)` x the footprint's short side: the ground overlap with every
//! stored keyframe is below `min_overlap`. Re-flying mapped ground adds nothing.
//!
//! # Memory
//! 40 bytes per feature (2 x f32 ground position + 32-byte descriptor) plus ~64 bytes per
//! keyframe: 500 features -> 20 KiB per keyframe. At 50 m height the footprint's short side
//! is 75 m and keyframes come every 30 m: ~0.65 MiB per km of path (measured by
//! `scripts/bench-vision`). Beyond `max_keyframes` the oldest keyframe is culled, so memory
//! is bounded on any flight length.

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
pub fn hamming(a: &Descriptor, b: &Descriptor) -> u32 {
    let mut d = 0;
    for k in 0..4 {
        let x = u64::from_le_bytes(a[8 * k..8 * k + 8].try_into().unwrap_or([0; 8]));
        let y = u64::from_le_bytes(b[8 * k..8 * k + 8].try_into().unwrap_or([0; 8]));
        d += (x ^ y).count_ones();
    }
    d
}

/// Features of one image, projected on the ground.
#[derive(Debug, Clone, Default)]
pub struct GroundFeatures {
    /// Ground offsets (east, north) from the point below the lens, metres.
    pub offsets_m: Vec<[f64; 2]>,
    /// Their descriptors.
    pub descriptors: Vec<Descriptor>,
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
}

impl MapKeyframe {
    /// Bytes this keyframe holds.
    pub fn bytes(&self) -> usize {
        std::mem::size_of::<Self>() + self.points_m.len() * (8 + 32)
    }
}

type Indexed = GeomWithData<[f64; 2], u32>;

/// The map.
#[derive(Debug)]
pub struct KeyframeMap {
    cfg: MapConfig,
    keyframes: BTreeMap<u32, MapKeyframe>,
    index: RTree<Indexed>,
    next_id: u32,
    /// Keyframes culled so far (oldest first) to respect `max_keyframes`.
    pub culled: usize,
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
    /// `footprint_m` would be a keyframe.
    pub fn wants(&self, center: [f64; 2], footprint_m: f64) -> bool {
        let spacing = (1.0 - self.cfg.min_overlap) * footprint_m;
        match self.index.nearest_neighbor(&center) {
            None => true,
            Some(g) => {
                let d = (g.geom()[0] - center[0]).hypot(g.geom()[1] - center[1]);
                d > spacing
            }
        }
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
        let kf = MapKeyframe {
            id,
            t_us: pose.t_us,
            camera_m,
            ground_center_m: center,
            footprint_m: footprint as f32,
            points_m: f
                .offsets_m
                .iter()
                .map(|o| [(camera_m[0] + o[0]) as f32, (camera_m[1] + o[1]) as f32])
                .collect(),
            descriptors: f.descriptors,
        };
        self.insert(kf);
        Ok(Some(id))
    }

    /// Inserts a keyframe (culling the oldest beyond `max_keyframes`).
    pub fn insert(&mut self, kf: MapKeyframe) {
        self.next_id = self.next_id.max(kf.id.saturating_add(1));
        self.index
            .insert(GeomWithData::new(kf.ground_center_m, kf.id));
        self.keyframes.insert(kf.id, kf);
        while self.keyframes.len() > self.cfg.max_keyframes {
            let Some((_, old)) = self.keyframes.pop_first() else {
                break;
            };
            self.index
                .remove(&GeomWithData::new(old.ground_center_m, old.id));
            self.culled += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kf(id: u32, x: f64) -> MapKeyframe {
        MapKeyframe {
            id,
            t_us: u64::from(id),
            camera_m: [x, 0.0],
            ground_center_m: [x, 0.0],
            footprint_m: 75.0,
            points_m: vec![[x as f32, 0.0]; 10],
            descriptors: vec![[0; 32]; 10],
        }
    }

    #[test]
    fn hamming_counts_bits() {
        let a = [0u8; 32];
        let mut b = [0u8; 32];
        b[0] = 0b1011;
        b[31] = 0x80;
        assert_eq!(hamming(&a, &b), 4);
        assert_eq!(hamming(&b, &b), 0);
    }

    #[test]
    fn selection_by_overlap_index_and_culling() {
        let mut m = KeyframeMap::new(MapConfig {
            max_keyframes: 10,
            ..MapConfig::default()
        });
        assert!(m.wants([0.0, 0.0], 75.0));
        m.insert(kf(0, 0.0));
        // 40 % of 75 m = 30 m.
        assert!(!m.wants([29.0, 0.0], 75.0));
        assert!(m.wants([31.0, 0.0], 75.0));
        for i in 1..15 {
            m.insert(kf(i, 30.0 * f64::from(i)));
        }
        assert_eq!(m.len(), 10);
        assert_eq!(m.culled, 5);
        assert!(m.get(4).is_none() && m.get(5).is_some());
        let near: Vec<u32> = m.near([301.0, 1.0], 35.0).iter().map(|k| k.id).collect();
        assert_eq!(near, vec![10, 11, 9]);
        // The culled ones are gone from the index too.
        assert!(m.near([0.0, 0.0], 100.0).is_empty());
    }
}
