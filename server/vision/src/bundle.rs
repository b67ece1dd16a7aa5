//! The bundle format shared by the offline tools, the console's export and the checks:
//!
//! ```text
//! BUNDLE/camera.yaml      ROS camera_info with the NOMINAL intrinsics
//! BUNDLE/tag.json         {"family": "tag36h11", "id": 0, "size_m": 0.03}
//! BUNDLE/samples.jsonl    {"image": "frames/000001.png", "t_secs": 0.0, "q_deg": [q1, .., q6]} a line
//! BUNDLE/frames/          8-bit grey or RGB PNGs
//! BUNDLE/handeye.json     {"base_from_camera": 4x4, "tool_from_tag": 4x4} (row-major, metres),
//!                         written by `vlink calibrate`, with what produced it
//! ```
//! A calibration bundle holds samples of the healthy arm, a recovery bundle frames of the faulty
//! arm; a broken joint's reading is whatever its dead encoder says.

use crate::camera_info;
use crate::error::VisionError;
use crate::image::GrayImage;
use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion};
use serde::{Deserialize, Serialize};
use std::io::Write;
use std::path::{Path, PathBuf};
use vlink_engine::camera::Intrinsics;
use vlink_engine::handeye::HandEye;

/// `tag.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TagSpec {
    /// Family name.
    pub family: String,
    /// Tag id.
    pub id: u32,
    /// Side of the black square, m.
    pub size_m: f64,
    /// Further tags of a tag cube, with their pose relative to the first tag. Absent for one tag.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub cube: Vec<CubeTag>,
}

/// A further tag of a tag cube in `tag.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CubeTag {
    /// Its id (same family and size).
    pub id: u32,
    /// Its pose in the first tag's frame, 4 x 4 row-major, metres.
    pub tag0_from_tag: [[f64; 4]; 4],
}

impl TagSpec {
    /// The cube's layout (`tag0_from_tag` of tags 1, 2, ...), checked.
    pub fn layout(&self) -> Result<Vec<Isometry3<f64>>, String> {
        self.cube
            .iter()
            .map(|c| from_rows(&c.tag0_from_tag, &format!("cube tag {}", c.id)))
            .collect()
    }
}

/// One line of `samples.jsonl`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SampleLine {
    /// Image path relative to the bundle.
    pub image: String,
    /// Time of the frame, s.
    pub t_secs: f64,
    /// Encoder readings, actuator degrees.
    pub q_deg: [f64; 6],
}

/// The intrinsics a calibration refined, kept beside it.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct RefinedIntrinsics {
    /// px.
    pub fx: f64,
    /// px.
    pub fy: f64,
    /// px.
    pub cx: f64,
    /// px.
    pub cy: f64,
    /// Distortion `[k1, k2, p1, p2, k3]` as refined (absent in files written before it was kept:
    /// then the nominal one).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dist: Option<[f64; 5]>,
}

/// `handeye.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HandEyeFile {
    /// The camera in the base frame, 4 x 4 row-major, metres.
    pub base_from_camera: [[f64; 4]; 4],
    /// The tag on the tool, 4 x 4 row-major, metres.
    pub tool_from_tag: [[f64; 4]; 4],
    /// The method that produced it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub method: Option<String>,
    /// Intrinsics refined with it (the nominal ones stay in camera.yaml).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub intrinsics: Option<RefinedIntrinsics>,
    /// Covariance of the 18 calibration corrections (camera rotation vector and translation on
    /// the left of base_from_camera, tag rotation vector and translation on the right of
    /// tool_from_tag, fx, fy, cx, cy, k1, k2), row-major; rad, m, px.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub covariance: Option<Vec<f64>>,
    /// Its RMS corner reprojection error, px: the error a view of the tag carries (a recovery's
    /// interval counts it once for every configuration seen).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rms_px: Option<f64>,
}

/// A 4 x 4 row-major matrix from a transform.
pub fn to_rows(t: &Isometry3<f64>) -> [[f64; 4]; 4] {
    let m = t.to_homogeneous();
    std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)]))
}

/// A transform from a 4 x 4 row-major matrix, checking that it is rigid.
pub fn from_rows(rows: &[[f64; 4]; 4], what: &str) -> Result<Isometry3<f64>, String> {
    let m = Matrix4::from_fn(|i, j| rows[i][j]);
    if m.iter().any(|v| !v.is_finite()) {
        return Err(format!("{what} has a non-finite entry"));
    }
    if (m[(3, 0)].abs() + m[(3, 1)].abs() + m[(3, 2)].abs() + (m[(3, 3)] - 1.0).abs()) > 1e-6 {
        return Err(format!("{what}: the last row must be 0 0 0 1"));
    }
    let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
    if (r.transpose() * r - Matrix3::identity()).abs().max() > 1e-4 || r.determinant() < 0.0 {
        return Err(format!("{what}: the rotation part is not a rotation"));
    }
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&r));
    Ok(Isometry3::from_parts(
        Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
        rot,
    ))
}

impl HandEyeFile {
    /// From a calibration.
    pub fn new(
        he: &HandEye,
        method: Option<String>,
        intrinsics: Option<&Intrinsics>,
        uncertainty: Option<&vlink_engine::handeye::Uncertainty>,
    ) -> Self {
        Self {
            base_from_camera: to_rows(&he.base_from_camera),
            tool_from_tag: to_rows(&he.tool_from_tag),
            method,
            covariance: uncertainty.map(|u| u.covariance.clone()),
            rms_px: None,
            intrinsics: intrinsics.map(|k| RefinedIntrinsics {
                fx: k.fx,
                fy: k.fy,
                cx: k.cx,
                cy: k.cy,
                dist: Some(k.dist),
            }),
        }
    }

    /// The same, with its reprojection error (px RMS; kept only when finite and not negative).
    pub fn with_rms_px(mut self, rms_px: f64) -> Self {
        self.rms_px = (rms_px.is_finite() && rms_px >= 0.0).then_some(rms_px);
        self
    }

    /// The reprojection error a view carries, px (0 when the file does not say).
    pub fn view_error_px(&self) -> f64 {
        self.rms_px
            .filter(|r| r.is_finite() && *r >= 0.0)
            .unwrap_or(0.0)
    }

    /// Reads and checks `handeye.json`.
    pub fn read(path: &Path) -> Result<Self, VisionError> {
        let p = path.to_string_lossy().to_string();
        let text = std::fs::read_to_string(path).map_err(|e| VisionError::Io {
            path: p.clone(),
            detail: e.to_string(),
        })?;
        let f: HandEyeFile = serde_json::from_str(&text).map_err(|e| VisionError::Format {
            path: p.clone(),
            detail: e.to_string(),
        })?;
        f.hand_eye()
            .map_err(|detail| VisionError::Format { path: p, detail })?;
        Ok(f)
    }

    /// The calibration it holds.
    pub fn hand_eye(&self) -> Result<HandEye, String> {
        Ok(HandEye {
            base_from_camera: from_rows(&self.base_from_camera, "base_from_camera")?,
            tool_from_tag: from_rows(&self.tool_from_tag, "tool_from_tag")?,
        })
    }

    /// The calibration's uncertainty, when the file has a well-formed one.
    pub fn uncertainty(&self) -> Option<vlink_engine::handeye::Uncertainty> {
        let c = self.covariance.as_ref()?;
        let n = vlink_engine::handeye::CALIBRATION_PARAMS;
        (c.len() == n * n && c.iter().all(|v| v.is_finite()) && (0..n).all(|i| c[i * n + i] >= 0.0))
            .then(|| vlink_engine::handeye::Uncertainty {
                covariance: c.clone(),
            })
    }

    /// The intrinsics to use with it: the nominal ones with the refined values applied (the
    /// pinhole's, and the distortion when the file keeps it).
    pub fn intrinsics(&self, nominal: &Intrinsics) -> Intrinsics {
        match self.intrinsics {
            Some(r) => Intrinsics {
                fx: r.fx,
                fy: r.fy,
                cx: r.cx,
                cy: r.cy,
                dist: r
                    .dist
                    .filter(|d| d.iter().all(|v| v.is_finite()))
                    .unwrap_or(nominal.dist),
                ..*nominal
            },
            None => *nominal,
        }
    }

    /// Writes it.
    pub fn write(&self, path: &Path) -> Result<(), VisionError> {
        let text = serde_json::to_string_pretty(self).map_err(|e| VisionError::Format {
            path: path.to_string_lossy().into(),
            detail: e.to_string(),
        })?;
        write_atomic(path, text.as_bytes())
    }
}

/// Writes through a temporary file and a rename, so a reader never sees half a file.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), VisionError> {
    let io = |e: std::io::Error| VisionError::Io {
        path: path.to_string_lossy().into(),
        detail: e.to_string(),
    };
    let tmp = path.with_extension("tmp");
    std::fs::write(&tmp, bytes).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}

/// A bundle on disk.
#[derive(Debug, Clone, PartialEq)]
pub struct Bundle {
    /// Its directory.
    pub dir: PathBuf,
    /// Nominal intrinsics.
    pub camera: Intrinsics,
    /// The tag.
    pub tag: TagSpec,
    /// The samples, in order.
    pub samples: Vec<SampleLine>,
}

impl Bundle {
    /// Reads and checks a bundle's camera, tag and samples (images are read on demand).
    pub fn read(dir: &Path) -> Result<Self, VisionError> {
        let name = |f: &str| dir.join(f).to_string_lossy().to_string();
        if !dir.is_dir() {
            return Err(VisionError::Io {
                path: dir.to_string_lossy().into(),
                detail: "not a directory".into(),
            });
        }
        let camera = camera_info::read(&dir.join("camera.yaml"))?;
        let tag_text =
            std::fs::read_to_string(dir.join("tag.json")).map_err(|e| VisionError::Io {
                path: name("tag.json"),
                detail: e.to_string(),
            })?;
        let tag: TagSpec = serde_json::from_str(&tag_text).map_err(|e| VisionError::Format {
            path: name("tag.json"),
            detail: e.to_string(),
        })?;
        crate::tag::check_family(&tag.family)?;
        tag.layout().map_err(|detail| VisionError::Format {
            path: name("tag.json"),
            detail,
        })?;
        if !(tag.size_m.is_finite() && tag.size_m > 0.0 && tag.size_m < 2.0) {
            return Err(VisionError::Format {
                path: name("tag.json"),
                detail: format!("size_m must be in (0, 2) m, got {}", tag.size_m),
            });
        }
        let text =
            std::fs::read_to_string(dir.join("samples.jsonl")).map_err(|e| VisionError::Io {
                path: name("samples.jsonl"),
                detail: e.to_string(),
            })?;
        let mut samples = Vec::new();
        for (i, line) in text.lines().enumerate() {
            if line.trim().is_empty() {
                continue;
            }
            let s: SampleLine = serde_json::from_str(line).map_err(|e| VisionError::Format {
                path: name("samples.jsonl"),
                detail: format!("line {}: {e}", i + 1),
            })?;
            if !s.t_secs.is_finite() || s.q_deg.iter().any(|v| !v.is_finite()) {
                return Err(VisionError::Format {
                    path: name("samples.jsonl"),
                    detail: format!("line {}: non-finite number", i + 1),
                });
            }
            if s.image.contains("..") || Path::new(&s.image).is_absolute() {
                return Err(VisionError::Format {
                    path: name("samples.jsonl"),
                    detail: format!("line {}: image path must stay inside the bundle", i + 1),
                });
            }
            samples.push(s);
        }
        Ok(Self {
            dir: dir.to_path_buf(),
            camera,
            tag,
            samples,
        })
    }

    /// Loads one sample's image.
    pub fn image(&self, s: &SampleLine) -> Result<GrayImage, VisionError> {
        GrayImage::read(&self.dir.join(&s.image))
    }

    /// The `handeye.json` path.
    pub fn handeye_path(&self) -> PathBuf {
        self.dir.join("handeye.json")
    }
}

/// Writes a bundle frame by frame.
pub struct BundleWriter {
    dir: PathBuf,
    samples: std::fs::File,
    count: usize,
}

impl BundleWriter {
    /// Creates the directory (it must not hold a bundle already) with its camera and tag files.
    pub fn create(dir: &Path, camera: &Intrinsics, tag: &TagSpec) -> Result<Self, VisionError> {
        let io = |p: &Path, e: std::io::Error| VisionError::Io {
            path: p.to_string_lossy().into(),
            detail: e.to_string(),
        };
        if dir.join("samples.jsonl").exists() {
            return Err(VisionError::Io {
                path: dir.to_string_lossy().into(),
                detail: "already holds a bundle; choose an empty directory".into(),
            });
        }
        std::fs::create_dir_all(dir.join("frames")).map_err(|e| io(dir, e))?;
        camera_info::write(&dir.join("camera.yaml"), camera, "vlink")?;
        let tag_text = serde_json::to_string(tag).map_err(|e| VisionError::Format {
            path: "tag.json".into(),
            detail: e.to_string(),
        })?;
        std::fs::write(dir.join("tag.json"), tag_text).map_err(|e| io(dir, e))?;
        let samples = std::fs::File::create(dir.join("samples.jsonl")).map_err(|e| io(dir, e))?;
        Ok(Self {
            dir: dir.to_path_buf(),
            samples,
            count: 0,
        })
    }

    /// Appends a frame already encoded as PNG (as a recording keeps it) and its readings
    /// (degrees).
    pub fn push_png(
        &mut self,
        png: &[u8],
        t_secs: f64,
        q_deg: [f64; 6],
    ) -> Result<(), VisionError> {
        if !png.starts_with(b"\x89PNG\r\n\x1a\n") {
            return Err(VisionError::Format {
                path: self.dir.to_string_lossy().into(),
                detail: format!("frame {}: not a PNG image", self.count + 1),
            });
        }
        self.count += 1;
        let rel = format!("frames/{:06}.png", self.count);
        std::fs::write(self.dir.join(&rel), png).map_err(|e| VisionError::Io {
            path: self.dir.join(&rel).to_string_lossy().into(),
            detail: e.to_string(),
        })?;
        self.sample_line(rel, t_secs, q_deg)
    }

    fn sample_line(
        &mut self,
        rel: String,
        t_secs: f64,
        q_deg: [f64; 6],
    ) -> Result<(), VisionError> {
        let line = serde_json::to_string(&SampleLine {
            image: rel,
            t_secs,
            q_deg,
        })
        .map_err(|e| VisionError::Format {
            path: "samples.jsonl".into(),
            detail: e.to_string(),
        })?;
        writeln!(self.samples, "{line}").map_err(|e| VisionError::Io {
            path: self.dir.join("samples.jsonl").to_string_lossy().into(),
            detail: e.to_string(),
        })
    }

    /// Appends a frame and its readings (degrees).
    pub fn push(
        &mut self,
        image: &GrayImage,
        t_secs: f64,
        q_deg: [f64; 6],
    ) -> Result<(), VisionError> {
        self.count += 1;
        let rel = format!("frames/{:06}.png", self.count);
        image.write_png(&self.dir.join(&rel))?;
        self.sample_line(rel, t_secs, q_deg)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn refined() -> Intrinsics {
        Intrinsics {
            width: 640,
            height: 480,
            fx: 601.5,
            fy: 599.0,
            cx: 322.0,
            cy: 238.5,
            dist: [-0.045, 0.07, 0.0004, -0.0003, 0.0],
        }
    }

    #[test]
    fn a_calibration_read_back_keeps_its_refined_distortion_and_an_older_file_the_nominal() {
        let nominal = Intrinsics {
            fx: 600.0,
            fy: 600.0,
            cx: 320.0,
            cy: 240.0,
            dist: [-0.04, 0.06, 0.0, 0.0, 0.0],
            ..refined()
        };
        let he = HandEye {
            base_from_camera: Isometry3::translation(0.1, -0.2, 0.5),
            tool_from_tag: Isometry3::translation(0.0, 0.0, 0.1),
        };
        let dir = std::env::temp_dir().join(format!("vlink-handeye-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let path = dir.join("handeye.json");
        HandEyeFile::new(&he, Some("park".into()), Some(&refined()), None)
            .write(&path)
            .expect("written");
        let back = HandEyeFile::read(&path).expect("read");
        assert_eq!(back.intrinsics(&nominal), refined());
        // A file from before the distortion was kept: the pinhole refined, the nominal distortion.
        let mut old: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&path).expect("text")).expect("json");
        old["intrinsics"]
            .as_object_mut()
            .expect("intrinsics")
            .remove("dist");
        let old: HandEyeFile = serde_json::from_value(old).expect("an older file");
        let k = old.intrinsics(&nominal);
        assert_eq!((k.fx, k.cy), (601.5, 238.5));
        assert_eq!(k.dist, nominal.dist);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
