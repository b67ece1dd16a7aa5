//! Camera sources behind one interface: the simulated cell, a V4L2 device through OpenCV's
//! VideoCapture, and a replay of a folder of images or a video file.

use crate::error::VisionError;
use crate::image::GrayImage;
use crate::sim::SimCell;
use opencv::prelude::*;
use opencv::videoio::VideoCapture;
use std::path::{Path, PathBuf};
use vlink_engine::rng::SplitMix64;
use vlink_engine::robot::Joints;

/// A source of grey frames.
pub trait FrameSource {
    /// The next frame; None when a replay has ended.
    fn next_frame(&mut self) -> Result<Option<GrayImage>, VisionError>;
}

/// The simulated camera: renders the cell at whatever true joints it is given.
pub struct SimSource<'a> {
    cell: &'a SimCell,
    /// The arm's true joints, set by the simulation.
    pub q_true: Joints,
    rng: SplitMix64,
}

impl<'a> SimSource<'a> {
    /// A simulated camera on `cell`.
    pub fn new(cell: &'a SimCell, q_true: Joints, seed: u64) -> Self {
        Self {
            cell,
            q_true,
            rng: SplitMix64::new(seed),
        }
    }
}

impl FrameSource for SimSource<'_> {
    fn next_frame(&mut self) -> Result<Option<GrayImage>, VisionError> {
        Ok(Some(self.cell.render(&self.q_true, &mut self.rng)))
    }
}

/// A V4L2 device (`/dev/videoN`) or a video file, through OpenCV.
pub struct CaptureSource {
    capture: VideoCapture,
    name: String,
}

impl CaptureSource {
    /// Opens a device by index.
    pub fn device(index: i32) -> Result<Self, VisionError> {
        let capture = VideoCapture::new(index, opencv::videoio::CAP_V4L2)?;
        if !capture.is_opened()? {
            return Err(VisionError::Camera(format!(
                "cannot open /dev/video{index}"
            )));
        }
        Ok(Self {
            capture,
            name: format!("/dev/video{index}"),
        })
    }

    /// Opens a video file.
    pub fn file(path: &Path) -> Result<Self, VisionError> {
        let name = path.to_string_lossy().to_string();
        let capture = VideoCapture::from_file(&name, opencv::videoio::CAP_ANY)?;
        if !capture.is_opened()? {
            return Err(VisionError::Camera(format!("cannot open the video {name}")));
        }
        Ok(Self { capture, name })
    }
}

impl FrameSource for CaptureSource {
    fn next_frame(&mut self) -> Result<Option<GrayImage>, VisionError> {
        let mut m = opencv::core::Mat::default();
        if !self.capture.read(&mut m)? || m.empty() {
            return Ok(None);
        }
        GrayImage::from_mat(&m)
            .map(Some)
            .map_err(|e| VisionError::Camera(format!("{}: {e}", self.name)))
    }
}

/// A folder of images, in name order.
pub struct FolderSource {
    files: Vec<PathBuf>,
    next: usize,
}

impl FolderSource {
    /// Lists the folder's PNG and JPEG files.
    pub fn new(dir: &Path) -> Result<Self, VisionError> {
        let read = std::fs::read_dir(dir).map_err(|e| VisionError::Io {
            path: dir.to_string_lossy().into(),
            detail: e.to_string(),
        })?;
        let mut files: Vec<PathBuf> = read
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                matches!(
                    p.extension()
                        .and_then(|e| e.to_str())
                        .map(str::to_ascii_lowercase)
                        .as_deref(),
                    Some("png" | "jpg" | "jpeg" | "pgm")
                )
            })
            .collect();
        files.sort();
        Ok(Self { files, next: 0 })
    }
}

impl FrameSource for FolderSource {
    fn next_frame(&mut self) -> Result<Option<GrayImage>, VisionError> {
        let Some(p) = self.files.get(self.next) else {
            return Ok(None);
        };
        self.next += 1;
        GrayImage::read(p).map(Some)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_folder_replays_its_images_in_order() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../../../shared/testdata/dt-apriltags");
        let mut src = FolderSource::new(&dir).expect("folder");
        let mut n = 0;
        while let Some(frame) = src.next_frame().expect("frame") {
            assert!(frame.width >= 640 && frame.height >= 480);
            n += 1;
        }
        assert!(n >= 26, "{n}");
        assert!(FolderSource::new(std::path::Path::new("/nonexistent")).is_err());
    }

    #[test]
    fn the_simulated_camera_renders_fresh_noise() {
        let cell = SimCell::new(
            vlink_engine::arms::jaco2(),
            crate::sim::SimConfig::default(),
        )
        .expect("cell");
        let mut src = SimSource::new(&cell, cell.robot.home, 1);
        let a = src.next_frame().expect("frame").expect("some");
        let b = src.next_frame().expect("frame").expect("some");
        assert_eq!((a.width, a.height), (640, 480));
        let differ = a.data.iter().zip(&b.data).filter(|(x, y)| x != y).count();
        assert!(differ > 100_000, "noise changes most pixels: {differ}");
        let mean_diff: f64 = a
            .data
            .iter()
            .zip(&b.data)
            .map(|(x, y)| (*x as f64 - *y as f64).abs())
            .sum::<f64>()
            / a.data.len() as f64;
        assert!(mean_diff < 4.0, "but only by the noise: {mean_diff}");
    }

    #[test]
    fn a_missing_video_is_an_error() {
        assert!(CaptureSource::file(std::path::Path::new("/nonexistent.avi")).is_err());
    }
}
