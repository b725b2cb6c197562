//! `homeward calibrate`: a camera's intrinsics and distortion from chessboard images, by
//! OpenCV's calibration (`findChessboardCorners`, `cornerSubPix`, `calibrateCamera`), printed
//! as the `[vision.camera]` section the daemon reads (docs/vision.md, "Calibrating a real
//! camera").
//!
//! Every image must be of the camera as mounted (same resolution, same focus, no digital
//! zoom); an image whose board is not found is skipped and named. At least
//! [`MIN_VIEWS`] views with the board found are needed; 10-20 views with the board tilted
//! by 20-45 degrees in every direction and covering the corners of the image give a
//! calibration worth flying on. The RMS reprojection error says how well the model fits
//! (well below a pixel for a good set). The sixth-order radial term k3 is held at 0 unless
//! asked for ([`Board::free_k3`]): views that do not reach the image corners leave it
//! unconstrained (measured on rendered views of a board in the middle third of the image:
//! k3 = 0.19 for a lens without distortion), as OpenCV's own guide advises for lenses that
//! are not wide-angle.

use super::VisionError;
use super::config::CameraConfig;
use opencv::core::{Mat, Point2f, Point3f, Size, TermCriteria, TermCriteria_Type, Vector};
use opencv::prelude::*;
use opencv::{calib3d, imgcodecs, imgproc};
use std::path::{Path, PathBuf};

/// Fewest views with the board found that a calibration is made from.
pub const MIN_VIEWS: usize = 3;

/// The chessboard: its inner corners (where four squares meet) and the square size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Board {
    /// Inner corners along a row.
    pub cols: u32,
    /// Inner corners along a column.
    pub rows: u32,
    /// Side of a square, metres.
    pub square_m: f64,
    /// Estimate k3 too (wide-angle lenses, views reaching the image corners).
    pub free_k3: bool,
}

impl Board {
    /// From `COLSxROWS` (inner corners, e.g. `9x6` for a board of 10 x 7 squares) and the
    /// square side in millimetres; the error names what is wrong.
    pub fn parse(corners: &str, square_mm: f64) -> Result<Self, String> {
        let (c, r) = corners
            .split_once(['x', 'X'])
            .ok_or_else(|| format!("--board {corners:?}: expected COLSxROWS, e.g. 9x6"))?;
        let n = |s: &str| {
            s.trim()
                .parse::<u32>()
                .ok()
                .filter(|v| (2..=100).contains(v))
                .ok_or_else(|| format!("--board {corners:?}: {s:?} is not a count of 2-100"))
        };
        if !(square_mm.is_finite() && square_mm > 0.0 && square_mm <= 1000.0) {
            return Err(format!("--square-mm {square_mm}: must be within (0, 1000]"));
        }
        Ok(Self {
            cols: n(c)?,
            rows: n(r)?,
            square_m: square_mm / 1000.0,
            free_k3: false,
        })
    }

    fn size(&self) -> Size {
        Size::new(self.cols as i32, self.rows as i32)
    }

    /// The inner corners on the board's plane (z = 0), metres, row by row as OpenCV finds them.
    fn object_points(&self) -> Vector<Point3f> {
        let mut v = Vector::new();
        for r in 0..self.rows {
            for c in 0..self.cols {
                v.push(Point3f::new(
                    (f64::from(c) * self.square_m) as f32,
                    (f64::from(r) * self.square_m) as f32,
                    0.0,
                ));
            }
        }
        v
    }
}

/// A calibration and what it was made from.
#[derive(Debug, Clone)]
pub struct Calibration {
    /// The camera (mount: nadir; set `mount_rpy_deg` for another mount).
    pub camera: CameraConfig,
    /// RMS reprojection error over every corner of every view used, pixels.
    pub rms_px: f64,
    /// The views used.
    pub used: Vec<String>,
    /// The views skipped, with why.
    pub skipped: Vec<(String, String)>,
}

impl Calibration {
    /// The `[vision.camera]` section, with a comment saying what it was made from.
    pub fn to_toml(&self) -> String {
        let c = &self.camera;
        let d = c.distortion;
        format!(
            "# homeward calibrate: {} views used, {} skipped, RMS reprojection error {:.3} px\n\
             [vision.camera]\n\
             width_px = {}\n\
             height_px = {}\n\
             fx_px = {:.3}\n\
             fy_px = {:.3}\n\
             cx_px = {:.3}\n\
             cy_px = {:.3}\n\
             # OpenCV [k1, k2, p1, p2, k3]\n\
             distortion = [{:.6}, {:.6}, {:.6}, {:.6}, {:.6}]\n\
             # Camera mount relative to nadir (FRD roll, pitch, yaw, degrees): measure and set.\n\
             mount_rpy_deg = [0.0, 0.0, 0.0]\n\
             # Delivery latency, exposure to arrival, ms: measure (`homeward camera-latency`).\n\
             latency_ms = 0.0\n",
            self.used.len(),
            self.skipped.len(),
            self.rms_px,
            c.width_px,
            c.height_px,
            c.fx_px,
            c.fy_px,
            c.cx_px,
            c.cy_px,
            d[0],
            d[1],
            d[2],
            d[3],
            d[4]
        )
    }
}

/// Calibrates from image files (any format OpenCV reads); unreadable ones are skipped.
pub fn calibrate_files(paths: &[PathBuf], board: Board) -> Result<Calibration, VisionError> {
    let mut views = Vec::new();
    let mut unreadable = Vec::new();
    for p in paths {
        match read_grey(p) {
            Ok(m) => views.push((p.display().to_string(), m)),
            Err(why) => unreadable.push((p.display().to_string(), why)),
        }
    }
    calibrate_with(&views, board, unreadable)
}

fn read_grey(p: &Path) -> Result<Mat, String> {
    let name = p
        .to_str()
        .ok_or_else(|| "the path is not UTF-8".to_string())?;
    let m = imgcodecs::imread(name, imgcodecs::IMREAD_GRAYSCALE).map_err(|e| e.to_string())?;
    if m.empty() {
        return Err("not an image OpenCV can read".into());
    }
    Ok(m)
}

/// Calibrates from grey images (name, image); the first found board's image size is the
/// camera's, images of another size are skipped.
pub fn calibrate(views: &[(String, Mat)], board: Board) -> Result<Calibration, VisionError> {
    calibrate_with(views, board, Vec::new())
}

fn calibrate_with(
    views: &[(String, Mat)],
    board: Board,
    mut skipped: Vec<(String, String)>,
) -> Result<Calibration, VisionError> {
    let mut object: Vector<Vector<Point3f>> = Vector::new();
    let mut image: Vector<Vector<Point2f>> = Vector::new();
    let mut used = Vec::new();
    let offered = views.len() + skipped.len();
    let mut size: Option<Size> = None;
    let criteria = TermCriteria::new(
        TermCriteria_Type::COUNT as i32 + TermCriteria_Type::EPS as i32,
        30,
        1e-3,
    )?;
    for (name, img) in views {
        let s = img.size()?;
        if img.channels() != 1 {
            skipped.push((name.clone(), "not a grey image".into()));
            continue;
        }
        if let Some(want) = size
            && want != s
        {
            skipped.push((
                name.clone(),
                format!(
                    "{}x{} px, the others {}x{}",
                    s.width, s.height, want.width, want.height
                ),
            ));
            continue;
        }
        let mut corners: Vector<Point2f> = Vector::new();
        let flags = calib3d::CALIB_CB_ADAPTIVE_THRESH | calib3d::CALIB_CB_NORMALIZE_IMAGE;
        if !calib3d::find_chessboard_corners(img, board.size(), &mut corners, flags)? {
            skipped.push((
                name.clone(),
                format!("no {}x{} board found", board.cols, board.rows),
            ));
            continue;
        }
        imgproc::corner_sub_pix(
            img,
            &mut corners,
            Size::new(11, 11),
            Size::new(-1, -1),
            criteria,
        )?;
        size = Some(s);
        object.push(board.object_points());
        image.push(corners);
        used.push(name.clone());
    }
    let Some(size) = size.filter(|_| used.len() >= MIN_VIEWS) else {
        return Err(VisionError::Frame {
            reason: format!(
                "calibration needs at least {MIN_VIEWS} views with the board found, got {} of {} \
                 (skipped: {})",
                used.len(),
                offered,
                skipped
                    .iter()
                    .map(|(n, w)| format!("{n}: {w}"))
                    .collect::<Vec<_>>()
                    .join("; ")
            ),
        });
    };
    let mut k = Mat::default();
    let mut dist = Mat::default();
    let (mut rvecs, mut tvecs) = (Vector::<Mat>::new(), Vector::<Mat>::new());
    let solve = TermCriteria::new(
        TermCriteria_Type::COUNT as i32 + TermCriteria_Type::EPS as i32,
        100,
        f64::EPSILON,
    )?;
    let rms_px = calib3d::calibrate_camera(
        &object,
        &image,
        size,
        &mut k,
        &mut dist,
        &mut rvecs,
        &mut tvecs,
        if board.free_k3 {
            0
        } else {
            calib3d::CALIB_FIX_K3
        },
        solve,
    )?;
    let at = |r: i32, c: i32| k.at_2d::<f64>(r, c).copied();
    let mut distortion = [0.0; 5];
    for (i, d) in distortion.iter_mut().enumerate() {
        *d = *dist.at::<f64>(i as i32)?;
    }
    let camera = CameraConfig {
        width_px: size.width as u32,
        height_px: size.height as u32,
        fx_px: at(0, 0)?,
        fy_px: at(1, 1)?,
        cx_px: at(0, 2)?,
        cy_px: at(1, 2)?,
        distortion,
        mount_rpy_deg: [0.0; 3],
        latency_ms: 0.0,
    };
    let finite = [
        camera.fx_px,
        camera.fy_px,
        camera.cx_px,
        camera.cy_px,
        rms_px,
    ]
    .iter()
    .chain(distortion.iter())
    .all(|v| v.is_finite());
    if !finite || camera.fx_px <= 0.0 || camera.fy_px <= 0.0 {
        return Err(VisionError::Frame {
            reason: format!("calibration did not converge: {camera:?}, RMS {rms_px} px"),
        });
    }
    Ok(Calibration {
        camera,
        rms_px,
        used,
        skipped,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use opencv::core::{CV_8UC1, Scalar};

    /// A camera and a rendered chessboard of `board` seen by it from `views` poses (board
    /// tilts, degrees, about its x and y axes), 0.5 m in front of it.
    fn render(cam: &CameraConfig, board: Board, tilts_deg: &[(f64, f64)]) -> Vec<(String, Mat)> {
        // The board texture: squares of 20 px, one square of margin (white) around it.
        let px = 20;
        let (sq_c, sq_r) = (board.cols as i32 + 1, board.rows as i32 + 1);
        let (tw, th) = ((sq_c + 2) * px, (sq_r + 2) * px);
        let mut tex = Mat::new_rows_cols_with_default(th, tw, CV_8UC1, Scalar::all(255.0)).unwrap();
        for r in 0..sq_r {
            for c in 0..sq_c {
                if (r + c) % 2 == 0 {
                    let rect = opencv::core::Rect::new((c + 1) * px, (r + 1) * px, px, px);
                    imgproc::rectangle(&mut tex, rect, Scalar::all(0.0), -1, imgproc::LINE_8, 0)
                        .unwrap();
                }
            }
        }
        let m_per_px = board.square_m / f64::from(px);
        tilts_deg
            .iter()
            .enumerate()
            .map(|(i, &(ax, ay))| {
                let (ax, ay) = (ax.to_radians(), ay.to_radians());
                // R = Ry(ay) Rx(ax); the board centred on the optical axis, 0.5 m away.
                let rx = nalgebra::Rotation3::from_axis_angle(&nalgebra::Vector3::x_axis(), ax);
                let ry = nalgebra::Rotation3::from_axis_angle(&nalgebra::Vector3::y_axis(), ay);
                let r = (ry * rx).into_inner();
                let (w_m, h_m) = (f64::from(tw) * m_per_px, f64::from(th) * m_per_px);
                let centre = r * nalgebra::Vector3::new(w_m / 2.0, h_m / 2.0, 0.0);
                let t = nalgebra::Vector3::new(0.0, 0.0, 0.5) - centre;
                let kmat = nalgebra::Matrix3::new(
                    cam.fx_px, 0.0, cam.cx_px, 0.0, cam.fy_px, cam.cy_px, 0.0, 0.0, 1.0,
                );
                // Texture pixel (u, v) -> board metres -> image: H = K [r1 r2 t] S.
                let s =
                    nalgebra::Matrix3::new(m_per_px, 0.0, 0.0, 0.0, m_per_px, 0.0, 0.0, 0.0, 1.0);
                let rt = nalgebra::Matrix3::from_columns(&[
                    r.column(0).into_owned(),
                    r.column(1).into_owned(),
                    t,
                ]);
                let h = kmat * rt * s;
                let hm = Mat::from_slice_2d(&[
                    [h[(0, 0)], h[(0, 1)], h[(0, 2)]],
                    [h[(1, 0)], h[(1, 1)], h[(1, 2)]],
                    [h[(2, 0)], h[(2, 1)], h[(2, 2)]],
                ])
                .unwrap();
                let mut out = Mat::default();
                imgproc::warp_perspective(
                    &tex,
                    &mut out,
                    &hm,
                    Size::new(cam.width_px as i32, cam.height_px as i32),
                    imgproc::INTER_LINEAR,
                    opencv::core::BORDER_CONSTANT,
                    Scalar::all(128.0),
                )
                .unwrap();
                (format!("view-{i}"), out)
            })
            .collect()
    }

    #[test]
    fn rendered_views_of_a_board_give_back_the_camera() {
        let cam = CameraConfig {
            fx_px: 520.0,
            fy_px: 515.0,
            cx_px: 322.0,
            cy_px: 236.0,
            ..CameraConfig::sitl_default()
        };
        let board = Board::parse("9x6", 25.0).unwrap();
        let tilts = [
            (0.0, 0.0),
            (25.0, 0.0),
            (-25.0, 0.0),
            (0.0, 25.0),
            (0.0, -25.0),
            (20.0, 20.0),
            (-20.0, 20.0),
            (20.0, -20.0),
            (-20.0, -20.0),
        ];
        let mut views = render(&cam, board, &tilts);
        // A view without a board, and one of another size: skipped, by name.
        views.push((
            "blank".into(),
            Mat::new_rows_cols_with_default(480, 640, CV_8UC1, Scalar::all(90.0)).unwrap(),
        ));
        views.push((
            "small".into(),
            Mat::new_rows_cols_with_default(240, 320, CV_8UC1, Scalar::all(90.0)).unwrap(),
        ));
        let cal = calibrate(&views, board).unwrap();
        assert_eq!(cal.used.len(), tilts.len(), "{:?}", cal.skipped);
        let skipped: Vec<_> = cal.skipped.iter().map(|(n, _)| n.as_str()).collect();
        assert_eq!(skipped, ["blank", "small"]);
        let c = &cal.camera;
        assert_eq!((c.width_px, c.height_px), (640, 480));
        assert!((c.fx_px - cam.fx_px).abs() / cam.fx_px < 0.01, "{c:?}");
        assert!((c.fy_px - cam.fy_px).abs() / cam.fy_px < 0.01, "{c:?}");
        assert!(
            (c.cx_px - cam.cx_px).abs() < 3.0 && (c.cy_px - cam.cy_px).abs() < 3.0,
            "{c:?}"
        );
        assert!(cal.rms_px < 0.5, "{}", cal.rms_px);
        assert!(c.distortion.iter().all(|d| d.abs() < 0.05), "{c:?}");
        // The section the daemon reads back.
        let text = cal.to_toml();
        let v: toml::Value = toml::from_str(&text).unwrap();
        let back: CameraConfig = v["vision"]["camera"].clone().try_into().unwrap();
        assert!((back.fx_px - c.fx_px).abs() < 1e-3, "{text}");
    }

    #[test]
    fn too_few_views_or_a_bad_board_spec_are_refused_by_name() {
        let board = Board::parse("9x6", 25.0).unwrap();
        let blank = Mat::new_rows_cols_with_default(480, 640, CV_8UC1, Scalar::all(90.0)).unwrap();
        let err = calibrate(&[("a.png".into(), blank)], board)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("at least 3 views") && err.contains("a.png: no 9x6 board found"),
            "{err}"
        );
        assert!(Board::parse("9", 25.0).unwrap_err().contains("COLSxROWS"));
        assert!(Board::parse("9x1", 25.0).unwrap_err().contains("\"1\""));
        assert!(
            Board::parse("9x6", f64::NAN)
                .unwrap_err()
                .contains("--square-mm")
        );
        let missing = calibrate_files(&[PathBuf::from("/nonexistent/x.png")], board).unwrap_err();
        assert!(missing.to_string().contains("x.png"), "{missing}");
    }
}
