//! The lens of a flight's frames, and the part of each frame the dataset's camera would have
//! seen from the same pose.
//!
//! Both cameras look straight down from the same height, so the height cancels: the dataset's
//! footprint is the share `tan(hfov/2) / tan(lens/2)` of the photo's width, centred, whatever the
//! height. A frame is scaled so that share becomes the dataset's frame width, then the frame
//! is sampled from its centre, turned to face the direction of travel. A photo whose lens is
//! narrower than the dataset's camera does not hold the footprint, and is refused with the
//! figures.
//!
//! The lens, in order of preference: `--hfov-deg`; EXIF `FocalLengthIn35mmFilm` (read the way
//! camera makers state it, against the 43.27 mm diagonal of a 36 x 24 mm frame, so the
//! horizontal angle follows from the photo's own aspect); EXIF `FocalLength` with the sensor
//! width from `FocalPlaneXResolution`; otherwise the dataset camera's own, which the summary
//! says.

use exif::{Exif, In, Tag, Value};

use crate::camera::Camera;
pub use crate::dataset::provenance::{LensSource, LensUsed};

/// The diagonal of a 36 x 24 mm frame, millimetres.
const FULL_FRAME_DIAGONAL_MM: f64 = 43.266_615;

/// A frame's horizontal field of view and where it came from.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Lens {
    pub hfov_deg: f64,
    pub source: LensSource,
}

/// What a photo's EXIF says of its lens.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LensTags {
    pub focal_35mm_mm: Option<f64>,
    pub focal_mm: Option<f64>,
    /// Sensor width from `FocalPlaneXResolution` and its unit, for the EXIF image width.
    pub sensor_width_mm: Option<f64>,
}

impl LensTags {
    /// The lens tags of an EXIF block (zero or unreadable values count as absent).
    pub fn of(exif: &Exif) -> LensTags {
        let field = |tag| exif.get_field(tag, In::PRIMARY).map(|f| &f.value);
        let number = |tag| match field(tag) {
            Some(Value::Rational(v)) => v.first().map(|r| r.to_f64()),
            Some(value) => value.get_uint(0).map(f64::from),
            None => None,
        };
        let positive = |v: Option<f64>| v.filter(|v| v.is_finite() && *v > 0.0);
        let unit_mm = match field(Tag::FocalPlaneResolutionUnit).and_then(|v| v.get_uint(0)) {
            Some(3) => Some(10.0),
            Some(4) => Some(1.0),
            Some(5) => Some(0.001),
            // 2 (inch) is the default when the tag is absent.
            Some(2) | None => Some(25.4),
            Some(_) => None,
        };
        let pixels_per_unit = positive(number(Tag::FocalPlaneXResolution));
        let width_px = positive(field(Tag::PixelXDimension).and_then(|v| v.get_uint(0)).map(f64::from));
        let sensor_width_mm = match (pixels_per_unit, width_px, unit_mm) {
            (Some(density), Some(width), Some(unit)) => positive(Some(width / density * unit)),
            _ => None,
        };
        LensTags {
            focal_35mm_mm: positive(number(Tag::FocalLengthIn35mmFilm)),
            focal_mm: positive(number(Tag::FocalLength)),
            sensor_width_mm,
        }
    }
}

/// The lens of a `width_px` x `height_px` frame, from `--hfov-deg`, its tags, or the dataset's
/// camera.
pub fn lens(tags: &LensTags, width_px: u32, height_px: u32, flag_deg: Option<f64>, camera: &Camera) -> Lens {
    if let Some(hfov_deg) = flag_deg {
        return Lens { hfov_deg, source: LensSource::Flag };
    }
    if let Some(f35) = tags.focal_35mm_mm {
        let (w, h) = (f64::from(width_px), f64::from(height_px));
        let half_diagonal = (FULL_FRAME_DIAGONAL_MM / (2.0 * f35)).atan();
        let half_width = (half_diagonal.tan() * w / w.hypot(h)).atan();
        return Lens { hfov_deg: 2.0 * half_width.to_degrees(), source: LensSource::Exif35mm };
    }
    if let (Some(focal), Some(sensor)) = (tags.focal_mm, tags.sensor_width_mm) {
        return Lens {
            hfov_deg: 2.0 * (sensor / (2.0 * focal)).atan().to_degrees(),
            source: LensSource::ExifFocalPlane,
        };
    }
    Lens { hfov_deg: camera.hfov_deg, source: LensSource::Assumed }
}

/// The scale from photo pixels to dataset pixels that makes the dataset's footprint the
/// camera's frame width.
pub fn scale(width_px: u32, lens_hfov_deg: f64, camera: &Camera) -> f64 {
    let share = (camera.hfov_deg.to_radians() / 2.0).tan() / (lens_hfov_deg.to_radians() / 2.0).tan();
    f64::from(camera.width_px) / (f64::from(width_px) * share)
}

/// A photo that does not hold the dataset's footprint: the ground each sees at the frame's
/// height, metres (width, height).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Uncovered {
    pub photo_m: (f64, f64),
    pub footprint_m: (f64, f64),
}

impl Uncovered {
    pub fn describe(&self, lens: &Lens, camera: &Camera, altitude_m: f64) -> String {
        format!(
            "the photo covers {:.1} x {:.1} m of ground at {altitude_m:.1} m (its lens {:.1} deg wide, from {}), \
             less than the {:.1} x {:.1} m the dataset's camera sees there ({:.1} deg): its lens is too narrow \
             for the dataset",
            self.photo_m.0,
            self.photo_m.1,
            lens.hfov_deg,
            lens.source.describe(),
            self.footprint_m.0,
            self.footprint_m.1,
            camera.hfov_deg
        )
    }
}

/// The size a photo is scaled to, or what it fails to cover (at `altitude_m`, for the figures).
///
/// # Errors
/// The scaled photo is smaller than the camera's frame in either direction (by more than half a
/// pixel).
pub fn scaled_size(
    width_px: u32,
    height_px: u32,
    lens_hfov_deg: f64,
    camera: &Camera,
    altitude_m: f64,
) -> Result<(u32, u32), Uncovered> {
    let s = scale(width_px, lens_hfov_deg, camera);
    let (w, h) = ((f64::from(width_px) * s).round(), (f64::from(height_px) * s).round());
    if w < f64::from(camera.width_px) || h < f64::from(camera.height_px) {
        let footprint_m = camera.footprint_m(altitude_m);
        let metres_per_px = footprint_m.0 / f64::from(camera.width_px) * s;
        return Err(Uncovered {
            photo_m: (f64::from(width_px) * metres_per_px, f64::from(height_px) * metres_per_px),
            footprint_m,
        });
    }
    Ok((w as u32, h as u32))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_35mm_equivalent_is_read_against_the_diagonal_as_makers_state_it() {
        let camera = Camera::paper();
        // DJI Phantom 4 Pro: 8.8 mm on a 13.2 mm wide 3:2 sensor, stated as 24 mm: 73.7 deg.
        let p4p = lens(&LensTags { focal_35mm_mm: Some(24.0), ..Default::default() }, 5472, 3648, None, &camera);
        let physical = 2.0 * (6.6f64 / 8.8).atan().to_degrees();
        assert!((p4p.hfov_deg - physical).abs() < 0.1, "{} vs {physical}", p4p.hfov_deg);
        // The same sensor through its focal plane resolution: 5472 px over 13.2 mm.
        let tags = LensTags { focal_mm: Some(8.8), sensor_width_mm: Some(13.2), ..Default::default() };
        let plane = lens(&tags, 5472, 3648, None, &camera);
        assert_eq!(plane.source, LensSource::ExifFocalPlane);
        assert!((plane.hfov_deg - physical).abs() < 1e-9);
        // The flag wins; nothing known is the dataset's own.
        assert_eq!(lens(&tags, 10, 10, Some(50.0), &camera), Lens { hfov_deg: 50.0, source: LensSource::Flag });
        let none = lens(&LensTags::default(), 10, 10, None, &camera);
        assert_eq!(none, Lens { hfov_deg: camera.hfov_deg, source: LensSource::Assumed });
    }

    #[test]
    fn a_wider_lens_is_cropped_to_the_footprint_and_a_narrower_one_refused_with_figures() {
        let camera = Camera::paper();
        // The dataset's own lens at 16:9: the frame as it is.
        assert_eq!(scaled_size(1920, 1080, camera.hfov_deg, &camera, 80.0), Ok((320, 180)));
        // Twice the footprint's tangent: the photo is scaled to twice the frame.
        let wide = 2.0 * (2.0 * (camera.hfov_deg.to_radians() / 2.0).tan()).atan().to_degrees();
        assert_eq!(scaled_size(1600, 1200, wide, &camera, 80.0), Ok((640, 480)));
        // A 24 mm-equivalent 3:2 photo is 73.7 deg wide: 120 m of the 134 m the camera sees at 80 m.
        let err = scaled_size(5472, 3648, 73.7, &camera, 80.0).unwrap_err();
        assert!((err.footprint_m.0 - 134.0).abs() < 0.01, "{err:?}");
        assert!((err.photo_m.0 - 2.0 * 80.0 * (36.85f64).to_radians().tan()).abs() < 0.01, "{err:?}");
        let text = err.describe(&Lens { hfov_deg: 73.7, source: LensSource::Exif35mm }, &camera, 80.0);
        assert!(text.contains("119.9 x 79.9 m") && text.contains("134.0 x 75.4 m"), "{text}");
    }
}
