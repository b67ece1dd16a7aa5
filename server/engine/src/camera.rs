//! The pinhole camera with OpenCV's radial-tangential ("plumb_bob") distortion, and the tag's
//! corner geometry: the projection model every vision estimator fits against.
//!
//! Conventions: the camera frame is OpenCV's optical frame (x right, y down, z forward). Pixel
//! coordinates are OpenCV's: the centre of the top-left pixel is (0, 0). AprilTag reports corners
//! with pixel centres at +0.5 (stack.md); the vision crate shifts them before they come here.
//! The tag frame is AprilTag's pose frame: origin at the centre of the black square, x right and
//! y down as printed, z into the printed face (away from a camera that sees it). Its corners, in
//! AprilTag's detection order, have the coordinates [`TAG_CORNERS`] (times half the side), which
//! is also the order `SOLVEPNP_IPPE_SQUARE` requires, so detections go to PnP as they come.

use nalgebra::{Isometry3, Point3, Vector2, Vector3};
use serde::{Deserialize, Serialize};

/// Intrinsics: focal lengths and principal point in pixels, distortion `[k1, k2, p1, p2, k3]`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    /// Image width, px.
    pub width: u32,
    /// Image height, px.
    pub height: u32,
    /// Focal length x, px.
    pub fx: f64,
    /// Focal length y, px.
    pub fy: f64,
    /// Principal point x, px.
    pub cx: f64,
    /// Principal point y, px.
    pub cy: f64,
    /// `[k1, k2, p1, p2, k3]`.
    pub dist: [f64; 5],
}

impl Intrinsics {
    /// A distortion-free camera.
    pub fn pinhole(width: u32, height: u32, fx: f64, fy: f64, cx: f64, cy: f64) -> Self {
        Self {
            width,
            height,
            fx,
            fy,
            cx,
            cy,
            dist: [0.0; 5],
        }
    }

    /// Applies the distortion to normalised coordinates `(x, y) = (X/Z, Y/Z)`.
    pub fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        let [k1, k2, p1, p2, k3] = self.dist;
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        let xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y;
        (xd, yd)
    }

    /// Inverts [`Intrinsics::distort`] by fixed-point iteration (converges for webcam-sized
    /// distortion inside the image).
    pub fn undistort(&self, xd: f64, yd: f64) -> (f64, f64) {
        let (mut x, mut y) = (xd, yd);
        for _ in 0..20 {
            let (dx, dy) = self.distort(x, y);
            let (ex, ey) = (dx - xd, dy - yd);
            x -= ex;
            y -= ey;
            if ex.abs() < 1e-12 && ey.abs() < 1e-12 {
                break;
            }
        }
        (x, y)
    }

    /// Pixel of a point in the camera frame, or None behind the camera.
    pub fn project(&self, p: &Vector3<f64>) -> Option<Vector2<f64>> {
        if p.z <= 1e-9 {
            return None;
        }
        let (xd, yd) = self.distort(p.x / p.z, p.y / p.z);
        Some(Vector2::new(self.fx * xd + self.cx, self.fy * yd + self.cy))
    }

    /// The unit ray (camera frame) through a pixel.
    pub fn ray(&self, u: f64, v: f64) -> Vector3<f64> {
        let (x, y) = self.undistort((u - self.cx) / self.fx, (v - self.cy) / self.fy);
        Vector3::new(x, y, 1.0).normalize()
    }

    /// Whether a pixel lies inside the image, `margin` px from its edges.
    pub fn contains(&self, px: &Vector2<f64>, margin: f64) -> bool {
        px.x >= margin - 0.5
            && px.y >= margin - 0.5
            && px.x <= self.width as f64 - 0.5 - margin
            && px.y <= self.height as f64 - 0.5 - margin
    }

    /// All values finite and focal lengths positive.
    pub fn is_valid(&self) -> bool {
        let v = [self.fx, self.fy, self.cx, self.cy];
        v.iter().chain(&self.dist).all(|x| x.is_finite())
            && self.fx > 0.0
            && self.fy > 0.0
            && self.width > 0
            && self.height > 0
    }
}

/// Tag corners in the tag frame for a black square of side `size_m`, in AprilTag's detection
/// order: bottom-left, bottom-right, top-right, top-left of the printed tag.
pub fn tag_corners(size_m: f64) -> [Point3<f64>; 4] {
    let s = size_m / 2.0;
    TAG_CORNERS.map(|[x, y]| Point3::new(x * s, y * s, 0.0))
}

/// Corner directions of [`tag_corners`]: (-1, 1), (1, 1), (1, -1), (-1, -1) times half the side
/// (y down: bottom-left first). The vision tests check AprilTag's detections come in this order.
pub const TAG_CORNERS: [[f64; 2]; 4] = [[-1.0, 1.0], [1.0, 1.0], [1.0, -1.0], [-1.0, -1.0]];

/// Pixels of the tag's corners seen from `camera_from_tag`, or None if one is behind the camera.
pub fn project_tag(
    k: &Intrinsics,
    camera_from_tag: &Isometry3<f64>,
    size_m: f64,
) -> Option<[Vector2<f64>; 4]> {
    let c = tag_corners(size_m);
    let mut out = [Vector2::zeros(); 4];
    for (o, p) in out.iter_mut().zip(&c) {
        *o = k.project(&(camera_from_tag * p).coords)?;
    }
    Some(out)
}

/// Whether the tag's printed face turns towards the camera by at least `min_cos` (cosine of the
/// angle between the face's outward normal, tag -z, and the line of sight to the camera).
pub fn tag_faces_camera(camera_from_tag: &Isometry3<f64>, min_cos: f64) -> bool {
    let normal = camera_from_tag.rotation * -Vector3::z();
    let to_camera = -camera_from_tag.translation.vector.normalize();
    normal.dot(&to_camera) >= min_cos
}

#[cfg(test)]
mod tests {
    use super::*;

    fn webcam() -> Intrinsics {
        Intrinsics {
            width: 640,
            height: 480,
            fx: 600.0,
            fy: 600.0,
            cx: 320.0,
            cy: 240.0,
            dist: [0.08, -0.15, 0.001, -0.0005, 0.05],
        }
    }

    #[test]
    fn undistort_inverts_distort() {
        let k = webcam();
        for (x, y) in [(0.0, 0.0), (0.3, -0.2), (-0.45, 0.35), (0.5, 0.38)] {
            let (xd, yd) = k.distort(x, y);
            let (xu, yu) = k.undistort(xd, yd);
            assert!((xu - x).abs() < 1e-10 && (yu - y).abs() < 1e-10);
        }
    }

    #[test]
    fn ray_and_project_agree() {
        let k = webcam();
        for (u, v) in [(320.0, 240.0), (10.0, 20.0), (630.0, 470.0), (100.0, 400.0)] {
            let r = k.ray(u, v) * 0.7;
            let px = k.project(&r).expect("in front");
            assert!((px.x - u).abs() < 1e-6 && (px.y - v).abs() < 1e-6);
        }
        assert!(k.project(&Vector3::new(0.0, 0.0, -1.0)).is_none());
    }

    #[test]
    fn tag_facing() {
        // A tag 0.5 m ahead with its z along the camera's (into the face) faces it.
        let t = Isometry3::new(Vector3::new(0.0, 0.0, 0.5), Vector3::zeros());
        assert!(tag_faces_camera(&t, 0.9));
        let away = Isometry3::new(
            Vector3::new(0.0, 0.0, 0.5),
            Vector3::new(std::f64::consts::PI, 0.0, 0.0),
        );
        assert!(!tag_faces_camera(&away, 0.0));
    }
}
