//! An 8-bit grey image, and PNG files through OpenCV's imgcodecs.

use crate::error::VisionError;
use opencv::core::{Mat, Vector};
use opencv::prelude::*;

/// An 8-bit grey image, row-major, top-left first.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct GrayImage {
    /// Width, px.
    pub width: usize,
    /// Height, px.
    pub height: usize,
    /// `width * height` bytes.
    pub data: Vec<u8>,
}

impl GrayImage {
    /// A blank image.
    pub fn new(width: usize, height: usize, value: u8) -> Self {
        Self {
            width,
            height,
            data: vec![value; width * height],
        }
    }

    /// The value at (x, y).
    pub fn get(&self, x: usize, y: usize) -> u8 {
        self.data[y * self.width + x]
    }

    /// A copy of the rectangle `[x0, x0 + w) x [y0, y0 + h)` (clipped to the image).
    pub fn crop(&self, x0: usize, y0: usize, w: usize, h: usize) -> GrayImage {
        let x1 = (x0 + w).min(self.width);
        let y1 = (y0 + h).min(self.height);
        let (x0, y0) = (x0.min(x1), y0.min(y1));
        let mut out = GrayImage::new(x1 - x0, y1 - y0, 0);
        for y in y0..y1 {
            out.data[(y - y0) * out.width..(y - y0 + 1) * out.width]
                .copy_from_slice(&self.data[y * self.width + x0..y * self.width + x1]);
        }
        out
    }

    pub(crate) fn to_mat(&self) -> Result<Mat, VisionError> {
        let m = Mat::new_rows_cols_with_data(self.height as i32, self.width as i32, &self.data)?;
        Ok(m.try_clone()?)
    }

    pub(crate) fn from_mat(m: &Mat) -> Result<Self, VisionError> {
        let grey = if m.channels() == 1 {
            m.try_clone()?
        } else {
            let mut g = Mat::default();
            let code = if m.channels() == 4 {
                opencv::imgproc::COLOR_BGRA2GRAY
            } else {
                opencv::imgproc::COLOR_BGR2GRAY
            };
            opencv::imgproc::cvt_color_def(m, &mut g, code)?;
            g
        };
        let grey = if grey.depth() == opencv::core::CV_8U {
            grey
        } else {
            let mut g = Mat::default();
            grey.convert_to(&mut g, opencv::core::CV_8U, 1.0 / 256.0, 0.0)?;
            g
        };
        let (w, h) = (grey.cols() as usize, grey.rows() as usize);
        let mut data = Vec::with_capacity(w * h);
        for y in 0..h as i32 {
            data.extend_from_slice(grey.at_row::<u8>(y)?);
        }
        Ok(Self {
            width: w,
            height: h,
            data,
        })
    }

    /// Reads a PNG (or any format OpenCV reads), grey or colour (converted to grey).
    pub fn read(path: &std::path::Path) -> Result<Self, VisionError> {
        let p = path.to_string_lossy().to_string();
        if !path.is_file() {
            return Err(VisionError::Io {
                path: p,
                detail: "no such file".into(),
            });
        }
        let m = opencv::imgcodecs::imread(&p, opencv::imgcodecs::IMREAD_UNCHANGED)?;
        if m.empty() {
            return Err(VisionError::Format {
                path: p,
                detail: "not an image OpenCV can read".into(),
            });
        }
        Self::from_mat(&m)
    }

    /// Decodes an encoded image (PNG, JPEG or any format OpenCV reads), grey or colour (converted
    /// to grey).
    pub fn decode(bytes: &[u8]) -> Result<Self, VisionError> {
        let buf = Vector::<u8>::from_slice(bytes);
        let m = opencv::imgcodecs::imdecode(&buf, opencv::imgcodecs::IMREAD_UNCHANGED)?;
        if m.empty() {
            return Err(VisionError::Format {
                path: "(in memory)".into(),
                detail: "not an image OpenCV can decode".into(),
            });
        }
        Self::from_mat(&m)
    }

    /// Writes a PNG.
    pub fn write_png(&self, path: &std::path::Path) -> Result<(), VisionError> {
        let p = path.to_string_lossy().to_string();
        let m = self.to_mat()?;
        let ok = opencv::imgcodecs::imwrite(&p, &m, &Vector::new())?;
        if ok {
            Ok(())
        } else {
            Err(VisionError::Io {
                path: p,
                detail: "OpenCV could not write it".into(),
            })
        }
    }

    /// Encodes as JPEG (for streaming).
    pub fn encode_jpeg(&self, quality: i32) -> Result<Vec<u8>, VisionError> {
        let m = self.to_mat()?;
        let mut buf = Vector::<u8>::new();
        let params = Vector::<i32>::from_slice(&[opencv::imgcodecs::IMWRITE_JPEG_QUALITY, quality]);
        opencv::imgcodecs::imencode(".jpg", &m, &mut buf, &params)?;
        Ok(buf.to_vec())
    }
}
