//! `RosCamera`: a camera's ROS 1 topics (sensor_msgs/Image, CompressedImage, CameraInfo).

use crate::error::LinkError;
use crate::goal::BoxFuture;
use crate::image::{
    compressed_frame, gray_frame, intrinsics, CameraIntrinsics, CompressedFrame, GrayFrame,
};
use crate::msgs::sensor_msgs;
use crate::session::{Connection, Session, SessionSettings, Wired, Wiring};
use roslibrust::ros1::NodeHandle;
use roslibrust::RosMessageType;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, Weak};
use std::time::{Duration, Instant};
use tokio::sync::watch;

/// Which topics to read. At least one of the image topics.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraConfig {
    pub master_uri: String,
    /// This process's node for the camera (separate from the arm's: `vlink_camera`).
    pub node_name: String,
    /// sensor_msgs/Image, decoded to grey (`/camera/image_raw`).
    pub image_topic: Option<String>,
    /// sensor_msgs/CompressedImage, handed over undecoded (`/camera/image_raw/compressed`).
    pub compressed_topic: Option<String>,
    /// sensor_msgs/CameraInfo (`/camera/camera_info`).
    pub camera_info_topic: Option<String>,
    /// Disconnected when no image arrived for this long (`None`: images are not required).
    pub stale_after: Option<Duration>,
    pub master_check_interval: Duration,
    pub call_timeout: Duration,
    pub retry_interval: Duration,
}

impl CameraConfig {
    /// `<namespace>/image_raw` and `<namespace>/camera_info`, as a ROS camera driver names them.
    pub fn new(master_uri: &str, namespace: &str) -> Self {
        let ns = namespace.trim_end_matches('/');
        Self {
            master_uri: master_uri.to_owned(),
            node_name: "vlink_camera".to_owned(),
            image_topic: Some(format!("{ns}/image_raw")),
            compressed_topic: None,
            camera_info_topic: Some(format!("{ns}/camera_info")),
            stale_after: None,
            master_check_interval: Duration::from_millis(250),
            call_timeout: Duration::from_secs(2),
            retry_interval: Duration::from_millis(500),
        }
    }
}

struct CamShared {
    config: CameraConfig,
    frames: watch::Sender<Option<Arc<GrayFrame>>>,
    compressed: watch::Sender<Option<Arc<CompressedFrame>>>,
    info: watch::Sender<Option<CameraIntrinsics>>,
    frame_count: AtomicU64,
    compressed_count: AtomicU64,
    last_image_at: Mutex<Option<Instant>>,
    last_error: Mutex<Option<String>>,
}

struct Cell {
    weak: Weak<Cell>,
    shared: CamShared,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Cell {
    fn on_image(&self, img: sensor_msgs::Image) {
        let s = &self.shared;
        let now = Instant::now();
        let seq = s.frame_count.fetch_add(1, Ordering::Relaxed) + 1;
        match gray_frame(&img, seq, now) {
            Ok(frame) => {
                *lock(&s.last_image_at) = Some(now);
                s.frames.send_replace(Some(Arc::new(frame)));
            }
            Err(e) => *lock(&s.last_error) = Some(e.to_string()),
        }
    }

    fn on_compressed(&self, img: sensor_msgs::CompressedImage) {
        let s = &self.shared;
        let now = Instant::now();
        let seq = s.compressed_count.fetch_add(1, Ordering::Relaxed) + 1;
        *lock(&s.last_image_at) = Some(now);
        s.compressed
            .send_replace(Some(Arc::new(compressed_frame(img, seq, now))));
    }
}

/// Subscribes `topic` on `node` and feeds every message to `f` on the live Cell.
async fn feed<T: RosMessageType>(
    node: &NodeHandle,
    topic: &str,
    weak: Weak<Cell>,
    f: fn(&Cell, T),
    wired: &mut Wired,
) -> Result<(), String> {
    // A short queue: a slow reader skips to the newest image.
    let mut sub = node
        .subscribe::<T>(topic, 2)
        .await
        .map_err(|e| format!("subscribing to {topic}: {e}"))?;
    wired
        .subscribed
        .push((topic.to_owned(), T::DESCRIPTION.ros_type_name.to_owned()));
    let topic = topic.to_owned();
    wired.tasks.push(tokio::spawn(async move {
        while let Some(m) = sub.next().await {
            let Some(cell) = weak.upgrade() else { return };
            match m {
                Ok(m) => f(&cell, m),
                Err(e) => tracing::debug!(topic = %topic, "{e}"),
            }
        }
    }));
    Ok(())
}

impl Wiring for Cell {
    fn wire<'a>(&'a self, node: &'a NodeHandle) -> BoxFuture<'a, Result<Wired, String>> {
        Box::pin(async move {
            let c = &self.shared.config;
            let mut wired = Wired::default();
            if let Some(t) = &c.image_topic {
                feed::<sensor_msgs::Image>(node, t, self.weak.clone(), Cell::on_image, &mut wired)
                    .await?;
            }
            if let Some(t) = &c.compressed_topic {
                feed::<sensor_msgs::CompressedImage>(
                    node,
                    t,
                    self.weak.clone(),
                    Cell::on_compressed,
                    &mut wired,
                )
                .await?;
            }
            if let Some(t) = &c.camera_info_topic {
                feed::<sensor_msgs::CameraInfo>(
                    node,
                    t,
                    self.weak.clone(),
                    |cell, m| {
                        cell.shared.info.send_replace(Some(intrinsics(&m)));
                    },
                    &mut wired,
                )
                .await?;
            }
            Ok(wired)
        })
    }

    fn health(&self, now: Instant) -> Result<(), String> {
        let c = &self.shared.config;
        let Some(limit) = c.stale_after else {
            return Ok(());
        };
        match *lock(&self.shared.last_image_at) {
            Some(t) if now.duration_since(t) <= limit => Ok(()),
            _ => Err(format!(
                "no image on {} for more than {:.2} s",
                c.image_topic
                    .as_deref()
                    .or(c.compressed_topic.as_deref())
                    .unwrap_or("?"),
                limit.as_secs_f64()
            )),
        }
    }
}

/// A camera's ROS 1 topics: the newest frame of each, the intrinsics, the connection.
pub struct RosCamera {
    cell: Arc<Cell>,
    session: Session,
}

impl RosCamera {
    /// Starts subscribing (and keeps at it across losses); fails only on a bad configuration.
    pub async fn connect(config: CameraConfig) -> Result<Self, LinkError> {
        if config.image_topic.is_none() && config.compressed_topic.is_none() {
            return Err(LinkError::Config(
                "a camera needs image_topic or compressed_topic".into(),
            ));
        }
        let settings = SessionSettings {
            master_uri: config.master_uri.clone(),
            node_name: format!("/{}", config.node_name.trim_start_matches('/')),
            master_check_interval: config.master_check_interval,
            call_timeout: config.call_timeout,
            retry_interval: config.retry_interval,
        };
        let cell = Arc::new_cyclic(|weak| Cell {
            weak: weak.clone(),
            shared: CamShared {
                config,
                frames: watch::channel(None).0,
                compressed: watch::channel(None).0,
                info: watch::channel(None).0,
                frame_count: AtomicU64::new(0),
                compressed_count: AtomicU64::new(0),
                last_image_at: Mutex::new(None),
                last_error: Mutex::new(None),
            },
        });
        let session = Session::start(settings, cell.clone());
        Ok(Self { cell, session })
    }

    /// The newest grey frame (newest wins: a slow reader skips frames).
    pub fn frames(&self) -> watch::Receiver<Option<Arc<GrayFrame>>> {
        self.cell.shared.frames.subscribe()
    }

    /// The newest compressed frame.
    pub fn compressed(&self) -> watch::Receiver<Option<Arc<CompressedFrame>>> {
        self.cell.shared.compressed.subscribe()
    }

    /// The newest camera_info.
    pub fn camera_info(&self) -> watch::Receiver<Option<CameraIntrinsics>> {
        self.cell.shared.info.subscribe()
    }

    pub fn connection(&self) -> watch::Receiver<Connection> {
        self.session.status()
    }

    /// Why the last image could not be decoded, if one could not.
    pub fn last_error(&self) -> Option<String> {
        lock(&self.cell.shared.last_error).clone()
    }
}
