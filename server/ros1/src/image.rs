//! sensor_msgs/Image into an 8-bit grey image; CompressedImage and CameraInfo as plain values.

use crate::msgs::sensor_msgs;
use crate::stamp::system_time;
use std::time::{Instant, SystemTime};

/// An 8-bit grey image decoded from a sensor_msgs/Image.
#[derive(Debug, Clone, PartialEq)]
pub struct GrayFrame {
    /// Our count of frames received on this topic (1 for the first).
    pub seq: u64,
    /// The image's `header.stamp` (acquisition time, the publisher's wall clock).
    pub stamp: SystemTime,
    pub received_at: Instant,
    /// The camera's optical frame (`header.frame_id`).
    pub frame_id: String,
    pub width_px: u32,
    pub height_px: u32,
    /// Row-major, `width_px * height_px` bytes, no padding.
    pub pixels: Vec<u8>,
    /// The encoding it arrived in (`mono8`, `rgb8`, ...).
    pub source_encoding: String,
}

/// A sensor_msgs/CompressedImage, handed over undecoded.
#[derive(Debug, Clone, PartialEq)]
pub struct CompressedFrame {
    pub seq: u64,
    pub stamp: SystemTime,
    pub received_at: Instant,
    pub frame_id: String,
    /// As published: `jpeg`, `png`, or image_transport's `rgb8; jpeg compressed bgr8`.
    pub format: String,
    /// The compressed bytes (a whole JPEG or PNG file).
    pub data: Vec<u8>,
}

/// A sensor_msgs/CameraInfo: the intrinsics of the images on the same camera namespace.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraIntrinsics {
    pub stamp: SystemTime,
    pub frame_id: String,
    pub width_px: u32,
    pub height_px: u32,
    /// `K`, row-major 3x3, pixels: `[fx, 0, cx, 0, fy, cy, 0, 0, 1]`.
    pub k_px: [f64; 9],
    /// `plumb_bob`, `rational_polynomial`, `equidistant`, ...
    pub distortion_model: String,
    /// `D`: the distortion model's coefficients (plumb_bob: k1, k2, t1, t2, k3).
    pub distortion: Vec<f64>,
    /// `R`, the rectification rotation (row-major 3x3).
    pub rectification: [f64; 9],
    /// `P`, the 3x4 projection of the rectified image, pixels.
    pub projection_px: [f64; 12],
}

/// Why an image could not be decoded.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ImageError {
    #[error("image encoding {0:?} is not supported (mono8, mono16, rgb8, bgr8, rgba8, bgra8 are)")]
    UnsupportedEncoding(String),
    #[error("image step {step} B is less than width {width_px} px x {bytes_per_pixel} B")]
    Step {
        step: u32,
        width_px: u32,
        bytes_per_pixel: u32,
    },
    #[error("image of {width_px} x {height_px} px has no pixels")]
    Empty { width_px: u32, height_px: u32 },
    #[error("image data has {got} B, {height_px} rows of step {step} B need {need} B")]
    Data {
        got: usize,
        need: usize,
        height_px: u32,
        step: u32,
    },
}

/// Grey level of an RGB pixel, as OpenCV's `cvtColor(RGB2GRAY)` computes it (BT.601 weights in
/// 14-bit fixed point, rounded), so a frame decoded here matches one OpenCV decodes.
fn luma(r: u8, g: u8, b: u8) -> u8 {
    ((r as u32 * 4899 + g as u32 * 9617 + b as u32 * 1868 + (1 << 13)) >> 14) as u8
}

/// Decodes an Image into `(width_px, height_px, pixels)`, 8-bit grey, rows unpadded.
pub fn to_gray(img: &sensor_msgs::Image) -> Result<(u32, u32, Vec<u8>), ImageError> {
    let bytes_per_pixel = match img.encoding.as_str() {
        "mono8" | "8UC1" => 1,
        "mono16" | "16UC1" => 2,
        "rgb8" | "bgr8" | "8UC3" => 3,
        "rgba8" | "bgra8" | "8UC4" => 4,
        other => return Err(ImageError::UnsupportedEncoding(other.to_owned())),
    };
    let (w, h, step) = (img.width as usize, img.height as usize, img.step as usize);
    // No pixels: nothing to decode (and no loop over rows of nothing, however many).
    if w == 0 || h == 0 {
        return Err(ImageError::Empty {
            width_px: img.width,
            height_px: img.height,
        });
    }
    let row_bytes = w.saturating_mul(bytes_per_pixel);
    if step < row_bytes {
        return Err(ImageError::Step {
            step: img.step,
            width_px: img.width,
            bytes_per_pixel: bytes_per_pixel as u32,
        });
    }
    // The last row needs only its pixels, not a whole step (sizes that overflow need more data
    // than any message has).
    let need = step
        .checked_mul(h - 1)
        .and_then(|n| n.checked_add(row_bytes))
        .unwrap_or(usize::MAX);
    if img.data.len() < need {
        return Err(ImageError::Data {
            got: img.data.len(),
            need,
            height_px: img.height,
            step: img.step,
        });
    }
    let mut out = Vec::with_capacity(w * h);
    for y in 0..h {
        let row = &img.data[y * step..y * step + row_bytes];
        match img.encoding.as_str() {
            "mono8" | "8UC1" => out.extend_from_slice(row),
            "mono16" | "16UC1" => {
                out.extend(row.chunks_exact(2).map(
                    |p| {
                        if img.is_bigendian != 0 {
                            p[0]
                        } else {
                            p[1]
                        }
                    },
                ))
            }
            "rgb8" | "rgba8" => out.extend(
                row.chunks_exact(bytes_per_pixel)
                    .map(|p| luma(p[0], p[1], p[2])),
            ),
            // 8UC3 / 8UC4 are OpenCV's default channel order: BGR(A).
            _ => out.extend(
                row.chunks_exact(bytes_per_pixel)
                    .map(|p| luma(p[2], p[1], p[0])),
            ),
        }
    }
    Ok((img.width, img.height, out))
}

/// A GrayFrame of an Image message.
pub fn gray_frame(
    img: &sensor_msgs::Image,
    seq: u64,
    received_at: Instant,
) -> Result<GrayFrame, ImageError> {
    let (width_px, height_px, pixels) = to_gray(img)?;
    Ok(GrayFrame {
        seq,
        stamp: system_time(&img.header.stamp),
        received_at,
        frame_id: img.header.frame_id.clone(),
        width_px,
        height_px,
        pixels,
        source_encoding: img.encoding.clone(),
    })
}

/// A CompressedFrame of a CompressedImage message.
pub fn compressed_frame(
    img: sensor_msgs::CompressedImage,
    seq: u64,
    received_at: Instant,
) -> CompressedFrame {
    CompressedFrame {
        seq,
        stamp: system_time(&img.header.stamp),
        received_at,
        frame_id: img.header.frame_id,
        format: img.format,
        data: img.data,
    }
}

/// The CameraIntrinsics of a CameraInfo message.
pub fn intrinsics(info: &sensor_msgs::CameraInfo) -> CameraIntrinsics {
    CameraIntrinsics {
        stamp: system_time(&info.header.stamp),
        frame_id: info.header.frame_id.clone(),
        width_px: info.width,
        height_px: info.height,
        k_px: info.K,
        distortion_model: info.distortion_model.clone(),
        distortion: info.D.clone(),
        rectification: info.R,
        projection_px: info.P,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn image(
        encoding: &str,
        width: u32,
        height: u32,
        step: u32,
        data: Vec<u8>,
    ) -> sensor_msgs::Image {
        sensor_msgs::Image {
            encoding: encoding.into(),
            width,
            height,
            step,
            data,
            ..Default::default()
        }
    }

    #[test]
    fn colour_orders_are_respected() {
        // One red and one blue pixel: red is brighter than blue under BT.601.
        let rgb = image("rgb8", 2, 1, 6, vec![255, 0, 0, 0, 0, 255]);
        let bgr = image("bgr8", 2, 1, 6, vec![0, 0, 255, 255, 0, 0]);
        let (_, _, a) = to_gray(&rgb).unwrap();
        let (_, _, b) = to_gray(&bgr).unwrap();
        assert_eq!(
            a,
            vec![76, 29],
            "OpenCV's RGB2GRAY gives 76 for red, 29 for blue"
        );
        assert_eq!(a, b);
        let rgba = image("rgba8", 1, 1, 4, vec![0, 255, 0, 9]);
        assert_eq!(to_gray(&rgba).unwrap().2, vec![150]);
        let white = image("bgr8", 1, 1, 3, vec![255, 255, 255]);
        assert_eq!(to_gray(&white).unwrap().2, vec![255]);
    }

    #[test]
    fn row_padding_is_dropped() {
        // 2x2 mono8 with a step of 4: two padding bytes per row.
        let img = image("mono8", 2, 2, 4, vec![1, 2, 99, 99, 3, 4, 99, 99]);
        assert_eq!(to_gray(&img).unwrap(), (2, 2, vec![1, 2, 3, 4]));
        // The last row's padding may be absent.
        let img = image("mono8", 2, 2, 4, vec![1, 2, 99, 99, 3, 4]);
        assert_eq!(to_gray(&img).unwrap().2, vec![1, 2, 3, 4]);
    }

    #[test]
    fn mono16_keeps_the_high_byte_in_either_endianness() {
        let mut little = image("mono16", 1, 1, 2, vec![0x34, 0x12]);
        assert_eq!(to_gray(&little).unwrap().2, vec![0x12]);
        little.is_bigendian = 1;
        little.data = vec![0x12, 0x34];
        assert_eq!(to_gray(&little).unwrap().2, vec![0x12]);
    }

    #[test]
    fn bad_images_name_the_problem() {
        let e = to_gray(&image("yuv422", 1, 1, 2, vec![0, 0])).unwrap_err();
        assert!(e.to_string().contains("\"yuv422\" is not supported"), "{e}");
        let e = to_gray(&image("rgb8", 4, 1, 6, vec![0; 12])).unwrap_err();
        assert_eq!(
            e.to_string(),
            "image step 6 B is less than width 4 px x 3 B"
        );
        let e = to_gray(&image("mono8", 4, 3, 4, vec![0; 10])).unwrap_err();
        assert_eq!(
            e.to_string(),
            "image data has 10 B, 3 rows of step 4 B need 12 B"
        );
    }

    #[test]
    fn hostile_sizes_are_refused_at_once() {
        // No pixels but four billion rows: refused before any row is looked at.
        let started = std::time::Instant::now();
        let e = to_gray(&image("mono8", 0, u32::MAX, 0, vec![])).unwrap_err();
        assert!(e.to_string().contains("has no pixels"), "{e}");
        // Sizes whose data size overflows need more than any message has.
        let e = to_gray(&image("rgb8", 1, u32::MAX, u32::MAX, vec![0; 16])).unwrap_err();
        assert!(e.to_string().contains("need"), "{e}");
        assert!(started.elapsed() < std::time::Duration::from_millis(50));
    }
}
