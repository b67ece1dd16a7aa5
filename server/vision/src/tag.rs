//! Tag families and their printed patterns, from the AprilTag library itself.

use crate::error::VisionError;

/// The families vlink can detect and render.
pub const FAMILIES: [&str; 5] = [
    "tag36h11",
    "tag25h9",
    "tag16h5",
    "tagStandard41h12",
    "tagCircle21h7",
];

/// Checks a family name.
pub fn check_family(name: &str) -> Result<(), VisionError> {
    if FAMILIES.contains(&name) {
        Ok(())
    } else {
        Err(VisionError::UnknownFamily {
            name: name.to_string(),
            known: FAMILIES.join(", "),
        })
    }
}

pub(crate) fn family(name: &str) -> Result<apriltag::Family, VisionError> {
    check_family(name)?;
    name.parse::<apriltag::Family>()
        .map_err(|_| VisionError::UnknownFamily {
            name: name.to_string(),
            known: FAMILIES.join(", "),
        })
}

/// A printed tag: `size x size` cells, 0 black, 255 white, row 0 at the top as printed.
/// `black_cells` is the side of the black square (what a tag's size measures), in cells; the
/// pattern is centred in the grid.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TagPattern {
    /// Cells per side of the whole pattern (the white border included).
    pub size: usize,
    /// Cells per side of the black square.
    pub black_cells: usize,
    /// Row-major cells.
    pub cells: Vec<u8>,
}

/// The printed pattern of tag `id` of `family_name`, drawn by AprilTag's `apriltag_to_image`.
pub fn pattern(family_name: &str, id: u32) -> Result<TagPattern, VisionError> {
    check_family(family_name)?;
    raw::pattern(family_name, id)
}

#[allow(unsafe_code)]
mod raw {
    //! The one place vlink calls AprilTag's C API directly: the crate's safe wrapper does not
    //! expose a family's codes or its drawing function.
    use super::TagPattern;
    use crate::error::VisionError;
    use apriltag_sys as sys;

    type Create = unsafe extern "C" fn() -> *mut sys::apriltag_family_t;
    type Destroy = unsafe extern "C" fn(*mut sys::apriltag_family_t);

    fn functions(name: &str) -> Option<(Create, Destroy)> {
        Some(match name {
            "tag36h11" => (sys::tag36h11_create, sys::tag36h11_destroy),
            "tag25h9" => (sys::tag25h9_create, sys::tag25h9_destroy),
            "tag16h5" => (sys::tag16h5_create, sys::tag16h5_destroy),
            "tagStandard41h12" => (sys::tagStandard41h12_create, sys::tagStandard41h12_destroy),
            "tagCircle21h7" => (sys::tagCircle21h7_create, sys::tagCircle21h7_destroy),
            _ => return None,
        })
    }

    pub(super) fn pattern(name: &str, id: u32) -> Result<TagPattern, VisionError> {
        let (create, destroy) = functions(name).ok_or_else(|| VisionError::UnknownFamily {
            name: name.into(),
            known: super::FAMILIES.join(", "),
        })?;
        // SAFETY: `create` returns a valid, owned family that `destroy` frees exactly once below;
        // `apriltag_to_image` is called only with an id below `ncodes` (it asserts otherwise) and
        // returns an owned image whose buffer holds `stride * height` bytes, read before
        // `image_u8_destroy` frees it.
        unsafe {
            let fam = create();
            if fam.is_null() {
                return Err(VisionError::Camera(format!(
                    "AprilTag could not create {name}"
                )));
            }
            let ncodes = (*fam).ncodes;
            if id >= ncodes {
                destroy(fam);
                return Err(VisionError::Format {
                    path: name.into(),
                    detail: format!("id {id} is not in the family ({ncodes} ids)"),
                });
            }
            let black_cells = (*fam).width_at_border as usize;
            let im = sys::apriltag_to_image(fam, id as i32);
            let (w, h, stride) = (
                (*im).width as usize,
                (*im).height as usize,
                (*im).stride as usize,
            );
            let buf = std::slice::from_raw_parts((*im).buf, stride * h);
            let mut cells = Vec::with_capacity(w * h);
            for y in 0..h {
                cells.extend_from_slice(&buf[y * stride..y * stride + w]);
            }
            sys::image_u8_destroy(im);
            destroy(fam);
            Ok(TagPattern {
                size: w,
                black_cells,
                cells,
            })
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tag36h11_id0_has_a_black_border_and_white_margin() {
        let p = pattern("tag36h11", 0).expect("pattern");
        assert_eq!((p.size, p.black_cells), (10, 8));
        // The outer ring is white, the next ring black.
        for i in 0..10 {
            assert_eq!(p.cells[i], 255);
            assert_eq!(p.cells[9 * 10 + i], 255);
        }
        for i in 1..9 {
            assert_eq!(p.cells[10 + i], 0, "top black ring");
            assert_eq!(p.cells[i * 10 + 1], 0, "left black ring");
        }
        assert!(pattern("tag36h11", 100_000).is_err());
        assert!(pattern("qr", 0).is_err());
    }
}
