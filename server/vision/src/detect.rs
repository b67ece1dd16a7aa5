//! AprilTag detection on a dedicated thread (the detector and its image are not `Send`), with an
//! optional search window around where the tag is predicted, falling back to the full frame.

use crate::error::VisionError;
use crate::image::GrayImage;
use nalgebra::Vector2;
use std::sync::mpsc;
use std::thread;

/// One detected tag.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Detection {
    /// The tag's id in its family.
    pub id: u32,
    /// The family.
    pub family: String,
    /// Corners in AprilTag's order and pixel convention (pixel centres at +0.5).
    pub corners_px: [[f64; 2]; 4],
    /// Bits corrected.
    pub hamming: u32,
    /// AprilTag's decision margin (higher is surer).
    pub decision_margin: f64,
}

impl Detection {
    /// Corners in OpenCV's pixel convention (the top-left pixel's centre at (0, 0)).
    pub fn corners_opencv(&self) -> [Vector2<f64>; 4] {
        self.corners_px.map(|[x, y]| Vector2::new(x - 0.5, y - 0.5))
    }
}

/// A search window in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Window {
    /// Left, px.
    pub x: usize,
    /// Top, px.
    pub y: usize,
    /// Width, px.
    pub width: usize,
    /// Height, px.
    pub height: usize,
}

impl Window {
    /// The box around predicted corner pixels, grown by `margin` px (at least 48 px across) and
    /// clipped to a `width x height` image. None when it falls outside the image.
    pub fn around(
        corners: &[Vector2<f64>],
        margin: f64,
        width: usize,
        height: usize,
    ) -> Option<Window> {
        let (mut x0, mut y0, mut x1, mut y1) = (
            f64::INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::NEG_INFINITY,
        );
        for c in corners {
            x0 = x0.min(c.x);
            y0 = y0.min(c.y);
            x1 = x1.max(c.x);
            y1 = y1.max(c.y);
        }
        let grow = margin
            .max(24.0 - 0.5 * (x1 - x0))
            .max(24.0 - 0.5 * (y1 - y0))
            .max(margin);
        let x0 = (x0 - grow).floor().max(0.0);
        let y0 = (y0 - grow).floor().max(0.0);
        let x1 = (x1 + grow).ceil().min(width as f64);
        let y1 = (y1 + grow).ceil().min(height as f64);
        if !(x1 > x0 + 8.0 && y1 > y0 + 8.0) {
            return None;
        }
        Some(Window {
            x: x0 as usize,
            y: y0 as usize,
            width: (x1 - x0) as usize,
            height: (y1 - y0) as usize,
        })
    }
}

/// Detector settings.
#[derive(Debug, Clone, PartialEq)]
pub struct DetectorConfig {
    /// Family name, e.g. "tag36h11".
    pub family: String,
    /// Bits the decoder may correct.
    pub max_hamming: usize,
    /// Decimation of the full frame (1: none). Windows are never decimated.
    pub decimation: f32,
    /// Detector threads.
    pub threads: u8,
}

impl Default for DetectorConfig {
    fn default() -> Self {
        Self {
            family: "tag36h11".into(),
            max_hamming: 1,
            decimation: 1.0,
            threads: 1,
        }
    }
}

struct Job {
    image: GrayImage,
    offset: (usize, usize),
    decimate: bool,
    reply: mpsc::Sender<Vec<Detection>>,
}

/// A detector running on its own thread. Cloning the handle shares the thread.
#[derive(Debug, Clone)]
pub struct TagDetector {
    jobs: mpsc::Sender<Job>,
    family: String,
}

impl TagDetector {
    /// Starts the detector thread.
    pub fn spawn(config: &DetectorConfig) -> Result<Self, VisionError> {
        crate::tag::check_family(&config.family)?;
        let (tx, rx) = mpsc::channel::<Job>();
        let (ready_tx, ready_rx) = mpsc::channel::<Result<(), String>>();
        let cfg = config.clone();
        let name = config.family.clone();
        thread::Builder::new()
            .name("apriltag".into())
            .spawn(move || {
                let built = crate::tag::family(&cfg.family)
                    .map_err(|e| e.to_string())
                    .and_then(|family| {
                        apriltag::Detector::builder()
                            .add_family_bits(family, cfg.max_hamming)
                            .build()
                            .map_err(|e| e.to_string())
                    });
                let mut detector = match built {
                    Ok(d) => {
                        let _ = ready_tx.send(Ok(()));
                        d
                    }
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                        return;
                    }
                };
                detector.set_thread_number(cfg.threads.max(1));
                detector.set_refine_edges(true);
                for job in rx {
                    detector.set_decimation(if job.decimate { cfg.decimation } else { 1.0 });
                    let found = run(&mut detector, &job.image, job.offset, &name);
                    let _ = job.reply.send(found);
                }
            })
            .map_err(|e| VisionError::Camera(format!("cannot start the detector thread: {e}")))?;
        match ready_rx.recv() {
            Ok(Ok(())) => Ok(Self {
                jobs: tx,
                family: config.family.clone(),
            }),
            Ok(Err(e)) => Err(VisionError::Camera(format!("AprilTag detector: {e}"))),
            Err(_) => Err(VisionError::DetectorStopped),
        }
    }

    /// The family this detector decodes.
    pub fn family(&self) -> &str {
        &self.family
    }

    /// Detects tags in the whole image.
    pub fn detect(&self, image: &GrayImage) -> Result<Vec<Detection>, VisionError> {
        self.submit(image.clone(), (0, 0), true)
    }

    /// Detects in `window` first; if that finds nothing, in the whole frame. Returns the
    /// detections and whether the window sufficed.
    pub fn detect_in(
        &self,
        image: &GrayImage,
        window: Option<Window>,
    ) -> Result<(Vec<Detection>, bool), VisionError> {
        if let Some(w) = window {
            let crop = image.crop(w.x, w.y, w.width, w.height);
            let found = self.submit(crop, (w.x, w.y), false)?;
            if !found.is_empty() {
                return Ok((found, true));
            }
        }
        Ok((self.detect(image)?, false))
    }

    fn submit(
        &self,
        image: GrayImage,
        offset: (usize, usize),
        decimate: bool,
    ) -> Result<Vec<Detection>, VisionError> {
        let (reply, answer) = mpsc::channel();
        self.jobs
            .send(Job {
                image,
                offset,
                decimate,
                reply,
            })
            .map_err(|_| VisionError::DetectorStopped)?;
        answer.recv().map_err(|_| VisionError::DetectorStopped)
    }
}

fn run(
    detector: &mut apriltag::Detector,
    image: &GrayImage,
    offset: (usize, usize),
    family: &str,
) -> Vec<Detection> {
    let Ok(mut im) = apriltag::Image::zeros_with_alignment(image.width, image.height, 96) else {
        return Vec::new();
    };
    for y in 0..image.height {
        for x in 0..image.width {
            im[(x, y)] = image.get(x, y);
        }
    }
    let (ox, oy) = (offset.0 as f64, offset.1 as f64);
    detector
        .detect(&im)
        .into_iter()
        .map(|d| Detection {
            id: d.id() as u32,
            family: family.to_string(),
            corners_px: d.corners().map(|[x, y]| [x + ox, y + oy]),
            hamming: d.hamming() as u32,
            decision_margin: d.decision_margin() as f64,
        })
        .collect()
}
