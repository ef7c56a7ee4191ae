//! Orthophoto input: opens any raster GDAL reads, holds its RGB pixels (in memory, or window by
//! window for maps beyond the memory budget: `raster.rs`) and converts between pixel, map-metre
//! and WGS84 coordinates. The only module that imports `gdal`.
//!
//! Coordinate frames:
//! - *pixel*: GDAL's convention, `(col, row)` with `(0, 0)` the top-left corner of the top-left
//!   pixel and pixel centres at half-integers.
//! - *map*: metres, x east and y north. For a projected CRS this is the CRS itself (scaled to
//!   metres if its linear unit is not the metre). For a geographic CRS (degrees) it is a local
//!   equirectangular frame centred on the raster, whose distortion over a 10 km map is below
//!   0.1 %; pixel <-> map stays affine in both cases, which keeps rendering a pure affine map.
//! - *WGS84*: latitude and longitude in degrees (EPSG:4326), computed through GDAL/PROJ.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use gdal::spatial_ref::{AxisMappingStrategy, CoordTransform, SpatialRef};
use gdal::Dataset;
use serde::{Deserialize, Serialize};

mod raster;

pub use raster::{
    map_memory_bytes, set_map_memory_mb, usable_memory_bytes, write_mosaic_vrt, Pixels, RasterWindows, Window,
    IN_MEMORY_BYTES_PER_PIXEL,
};

/// Mean Earth radius (IUGG), metres; used only by the local frame of geographic rasters.
const EARTH_RADIUS_M: f64 = 6_371_008.8;

/// Errors of opening and georeferencing an orthophoto.
#[derive(Debug, thiserror::Error)]
pub enum GeoError {
    #[error("{path}: file not found")]
    NotFound { path: PathBuf },
    #[error("{path}: GDAL cannot open it as a raster: {reason}")]
    Open { path: PathBuf, reason: String },
    #[error("{path}: has {bands} band(s); an RGB orthophoto needs at least 3")]
    TooFewBands { path: PathBuf, bands: usize },
    #[error("{path}: has no CRS; give one with --crs (for example EPSG:32618)")]
    NoCrs { path: PathBuf },
    #[error("{path}: CRS {crs:?} is not usable: {reason}")]
    BadCrs { path: PathBuf, crs: String, reason: String },
    #[error("{path}: no georeferencing (no geotransform and no world file)")]
    NoGeotransform { path: PathBuf },
    #[error("{path}: geotransform {transform:?} is degenerate (zero pixel area)")]
    DegenerateTransform { path: PathBuf, transform: [f64; 6] },
    #[error("{path}: reading band {band} failed: {reason}")]
    ReadBand { path: PathBuf, band: usize, reason: String },
    #[error("{path}: band {band} has data type {data_type}, which is not supported (need 8/16-bit integer or float)")]
    UnsupportedDataType { path: PathBuf, band: usize, data_type: String },
    #[error("{path}: raster of {width}x{height} px is empty")]
    Empty { path: PathBuf, width: usize, height: usize },
    #[error("coordinate transform to WGS84 failed: {reason}")]
    Transform { reason: String },
    #[error("{path}: cannot hold the raster in memory: its RGB alone needs {mib} MiB, more than this process can allocate; give a smaller --map-cache-mb so that it is read window by window")]
    OutOfMemory { path: PathBuf, mib: u64 },
    #[error("{path}: window {window:?} with a {bytes}-byte buffer does not fit the {width}x{height} px raster")]
    BadWindow { path: PathBuf, window: Window, width: usize, height: usize, bytes: usize },
    #[error("{path}: cannot write it: {reason}")]
    Write { path: PathBuf, reason: String },
}

/// A point in the map frame, metres (x east, y north).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct MapPoint {
    pub x_m: f64,
    pub y_m: f64,
}

impl MapPoint {
    pub const fn new(x_m: f64, y_m: f64) -> Self {
        Self { x_m, y_m }
    }

    /// Euclidean distance in metres.
    pub fn distance_to(self, other: MapPoint) -> f64 {
        (self.x_m - other.x_m).hypot(self.y_m - other.y_m)
    }

    /// Direction from `self` to `other`, degrees counter-clockwise from east, in (-180, 180].
    pub fn bearing_to_deg(self, other: MapPoint) -> f64 {
        (other.y_m - self.y_m).atan2(other.x_m - self.x_m).to_degrees()
    }

    /// `self` moved by `distance_m` towards `heading_deg` (counter-clockwise from east).
    pub fn offset(self, heading_deg: f64, distance_m: f64) -> MapPoint {
        let h = heading_deg.to_radians();
        MapPoint::new(self.x_m + distance_m * h.cos(), self.y_m + distance_m * h.sin())
    }

    pub fn is_finite(self) -> bool {
        self.x_m.is_finite() && self.y_m.is_finite()
    }
}

/// WGS84 latitude/longitude in degrees.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct LatLon {
    pub lat_deg: f64,
    pub lon_deg: f64,
}

/// A 2-D affine transform in GDAL's coefficient order:
/// `X = c0 + c1 * col + c2 * row`, `Y = c3 + c4 * col + c5 * row`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Affine(pub [f64; 6]);

impl Affine {
    pub fn apply(&self, u: f64, v: f64) -> (f64, f64) {
        let c = &self.0;
        (c[0] + c[1] * u + c[2] * v, c[3] + c[4] * u + c[5] * v)
    }

    /// The inverse transform, or `None` when the linear part is singular.
    pub fn inverse(&self) -> Option<Affine> {
        let c = &self.0;
        let det = c[1] * c[5] - c[2] * c[4];
        if det.abs() < 1e-18 || !det.is_finite() {
            return None;
        }
        let (a, b, d, e) = (c[5] / det, -c[2] / det, -c[4] / det, c[1] / det);
        Some(Affine([-(a * c[0] + b * c[3]), a, b, -(d * c[0] + e * c[3]), d, e]))
    }

    /// `self` after `inner`: `(self ∘ inner)(p) = self(inner(p))`.
    pub fn compose(&self, inner: &Affine) -> Affine {
        let s = &self.0;
        let i = &inner.0;
        Affine([
            s[0] + s[1] * i[0] + s[2] * i[3],
            s[1] * i[1] + s[2] * i[4],
            s[1] * i[2] + s[2] * i[5],
            s[3] + s[4] * i[0] + s[5] * i[3],
            s[4] * i[1] + s[5] * i[4],
            s[4] * i[2] + s[5] * i[5],
        ])
    }
}

/// How the raster's CRS maps to the metric map frame.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum MetricFrame {
    /// Projected CRS: map metres are CRS units times `metres_per_unit`.
    Projected { metres_per_unit: f64 },
    /// Geographic CRS: local equirectangular frame centred at `(lat0_deg, lon0_deg)`.
    LocalTangent { lat0_deg: f64, lon0_deg: f64 },
}

impl MetricFrame {
    /// Affine transform from native CRS coordinates to map metres.
    fn map_from_native(&self) -> Affine {
        match *self {
            MetricFrame::Projected { metres_per_unit: k } => Affine([0.0, k, 0.0, 0.0, 0.0, k]),
            MetricFrame::LocalTangent { lat0_deg, lon0_deg } => {
                let ky = EARTH_RADIUS_M * std::f64::consts::PI / 180.0; // metres per degree
                let kx = ky * lat0_deg.to_radians().cos();
                Affine([-kx * lon0_deg, kx, 0.0, -ky * lat0_deg, 0.0, ky])
            }
        }
    }
}

/// Georeferencing of an orthophoto: everything needed to go between pixel, map and WGS84.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Georef {
    /// The raster's CRS as WKT.
    pub crs_wkt: String,
    /// A short name of the CRS (for example `NAD83 / UTM zone 18N`).
    pub crs_name: String,
    /// `AUTHORITY:CODE` when GDAL can identify one.
    pub crs_code: Option<String>,
    pub frame: MetricFrame,
    /// Pixel `(col, row)` -> map metres.
    pub map_from_pixel: Affine,
    /// Map metres -> pixel `(col, row)`.
    pub pixel_from_map: Affine,
    pub width_px: usize,
    pub height_px: usize,
}

/// Axis-aligned bounds in map metres.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MapBounds {
    pub min_x_m: f64,
    pub min_y_m: f64,
    pub max_x_m: f64,
    pub max_y_m: f64,
}

impl MapBounds {
    pub fn width_m(&self) -> f64 {
        self.max_x_m - self.min_x_m
    }
    pub fn height_m(&self) -> f64 {
        self.max_y_m - self.min_y_m
    }
    pub fn centre(&self) -> MapPoint {
        MapPoint::new(0.5 * (self.min_x_m + self.max_x_m), 0.5 * (self.min_y_m + self.max_y_m))
    }
}

impl Georef {
    pub fn to_pixel(&self, p: MapPoint) -> (f64, f64) {
        self.pixel_from_map.apply(p.x_m, p.y_m)
    }

    pub fn to_map(&self, col: f64, row: f64) -> MapPoint {
        let (x, y) = self.map_from_pixel.apply(col, row);
        MapPoint::new(x, y)
    }

    /// Whether a map point falls on the raster (pixel coordinates inside its extent).
    pub fn contains(&self, p: MapPoint) -> bool {
        let (c, r) = self.to_pixel(p);
        c >= 0.0 && r >= 0.0 && c <= self.width_px as f64 && r <= self.height_px as f64
    }

    /// Ground sampling distance in metres per pixel (geometric mean of both axes).
    pub fn metres_per_pixel(&self) -> f64 {
        let c = &self.map_from_pixel.0;
        (c[1] * c[5] - c[2] * c[4]).abs().sqrt()
    }

    /// Bounds of the raster's four corners in map metres.
    pub fn bounds(&self) -> MapBounds {
        let (w, h) = (self.width_px as f64, self.height_px as f64);
        let corners = [(0.0, 0.0), (w, 0.0), (0.0, h), (w, h)].map(|(c, r)| self.to_map(c, r));
        let mut b = MapBounds {
            min_x_m: f64::INFINITY,
            min_y_m: f64::INFINITY,
            max_x_m: f64::NEG_INFINITY,
            max_y_m: f64::NEG_INFINITY,
        };
        for p in corners {
            b.min_x_m = b.min_x_m.min(p.x_m);
            b.min_y_m = b.min_y_m.min(p.y_m);
            b.max_x_m = b.max_x_m.max(p.x_m);
            b.max_y_m = b.max_y_m.max(p.y_m);
        }
        b
    }

    /// Native CRS coordinates of map points.
    fn native_from_map(&self) -> Affine {
        // map_from_native is invertible by construction (positive scale factors).
        let m = self.frame.map_from_native();
        m.inverse().unwrap_or(m)
    }

    fn native_srs(&self) -> Result<SpatialRef, GeoError> {
        let mut srs = SpatialRef::from_wkt(&self.crs_wkt)
            .map_err(|e| GeoError::Transform { reason: format!("raster CRS: {e}") })?;
        srs.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
        Ok(srs)
    }

    fn wgs84_srs() -> Result<SpatialRef, GeoError> {
        let mut srs =
            SpatialRef::from_epsg(4326).map_err(|e| GeoError::Transform { reason: format!("EPSG:4326: {e}") })?;
        srs.set_axis_mapping_strategy(AxisMappingStrategy::TraditionalGisOrder);
        Ok(srs)
    }

    /// WGS84 latitude/longitude of map points (one PROJ call for the whole slice).
    ///
    /// # Errors
    /// When PROJ cannot build or apply the transform.
    pub fn to_wgs84(&self, points: &[MapPoint]) -> Result<Vec<LatLon>, GeoError> {
        if points.is_empty() {
            return Ok(Vec::new());
        }
        let native = self.native_from_map();
        let mut xs = Vec::with_capacity(points.len());
        let mut ys = Vec::with_capacity(points.len());
        for p in points {
            let (x, y) = native.apply(p.x_m, p.y_m);
            xs.push(x);
            ys.push(y);
        }
        let mut zs = vec![0.0; points.len()];
        let transform = CoordTransform::new(&self.native_srs()?, &Self::wgs84_srs()?)
            .map_err(|e| GeoError::Transform { reason: e.to_string() })?;
        transform
            .transform_coords(&mut xs, &mut ys, &mut zs)
            .map_err(|e| GeoError::Transform { reason: e.to_string() })?;
        Ok(xs.into_iter().zip(ys).map(|(lon_deg, lat_deg)| LatLon { lat_deg, lon_deg }).collect())
    }

    /// Map points of WGS84 latitude/longitude (the inverse of [`Georef::to_wgs84`]).
    ///
    /// # Errors
    /// When PROJ cannot build or apply the transform.
    pub fn from_wgs84(&self, coords: &[LatLon]) -> Result<Vec<MapPoint>, GeoError> {
        if coords.is_empty() {
            return Ok(Vec::new());
        }
        let mut xs: Vec<f64> = coords.iter().map(|c| c.lon_deg).collect();
        let mut ys: Vec<f64> = coords.iter().map(|c| c.lat_deg).collect();
        let mut zs = vec![0.0; coords.len()];
        let transform = CoordTransform::new(&Self::wgs84_srs()?, &self.native_srs()?)
            .map_err(|e| GeoError::Transform { reason: e.to_string() })?;
        transform
            .transform_coords(&mut xs, &mut ys, &mut zs)
            .map_err(|e| GeoError::Transform { reason: e.to_string() })?;
        let map = self.frame.map_from_native();
        Ok(xs
            .into_iter()
            .zip(ys)
            .map(|(x, y)| {
                let (mx, my) = map.apply(x, y);
                MapPoint::new(mx, my)
            })
            .collect())
    }
}

/// An RGB orthophoto with its georeferencing; its pixels in memory or read by windows.
#[derive(Debug, Clone)]
pub struct Orthophoto {
    pub path: PathBuf,
    pub georef: Georef,
    /// The georeference it was opened with in place of its own, if any.
    pub given: Option<GivenGeoref>,
    pixels: Pixels,
}

/// Options for opening an orthophoto.
#[derive(Debug, Clone, Default)]
pub struct OpenOptions {
    /// A CRS (anything GDAL's `SetFromUserInput` takes, e.g. `EPSG:32618`) for rasters that
    /// carry none, such as a PNG with a world file. It overrides the file's own CRS.
    pub crs_override: Option<String>,
    /// A georeference from outside the file, used in place of the file's own (and of
    /// `crs_override`).
    pub given: Option<GivenGeoref>,
}

impl OpenOptions {
    /// Options that override the file's CRS only.
    pub fn with_crs(crs_override: Option<String>) -> OpenOptions {
        OpenOptions { crs_override, given: None }
    }
}

/// A raster's georeference as something other than the raster states it: a published
/// dataset's table of map corners (UAV-VisLoc's `satellite_coordinates_range.csv`) for a
/// satellite image that carries none.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct GivenGeoref {
    /// The CRS, as GDAL's `SetFromUserInput` takes it.
    pub crs: String,
    /// Pixel `(col, row)` -> native CRS coordinates (longitude, latitude for a geographic CRS).
    pub native_from_pixel: Affine,
    /// Where it was read from, for the dataset card and messages.
    pub from: String,
}

impl GivenGeoref {
    /// WGS84 latitude/longitude of the raster's outer corners (the left-top corner of its first
    /// pixel and the right-bottom corner of its last), for a raster of `width` x `height` px.
    ///
    /// # Errors
    /// Corners that are not numbers, are off the globe, or do not span an area with north up.
    pub fn from_corners(
        left_top: LatLon,
        right_bottom: LatLon,
        width: usize,
        height: usize,
        from: &str,
    ) -> Result<GivenGeoref, String> {
        let (lt, rb) = (left_top, right_bottom);
        let numbers = [lt.lat_deg, lt.lon_deg, rb.lat_deg, rb.lon_deg];
        if numbers.iter().any(|v| !v.is_finite()) {
            return Err(format!("corner coordinates {numbers:?} are not all numbers"));
        }
        if [lt.lat_deg, rb.lat_deg].iter().any(|v| v.abs() > 90.0)
            || [lt.lon_deg, rb.lon_deg].iter().any(|v| v.abs() > 180.0)
        {
            return Err(format!("corner coordinates {numbers:?} are off the globe"));
        }
        if !(lt.lat_deg > rb.lat_deg && rb.lon_deg > lt.lon_deg) {
            return Err(format!(
                "left-top corner (lat {}, lon {}) is not north-west of the right-bottom one (lat {}, lon {})",
                lt.lat_deg, lt.lon_deg, rb.lat_deg, rb.lon_deg
            ));
        }
        if width == 0 || height == 0 {
            return Err(format!("a raster of {width} x {height} px has no corners"));
        }
        Ok(GivenGeoref {
            crs: "EPSG:4326".into(),
            native_from_pixel: Affine([
                lt.lon_deg,
                (rb.lon_deg - lt.lon_deg) / width as f64,
                0.0,
                lt.lat_deg,
                0.0,
                (rb.lat_deg - lt.lat_deg) / height as f64,
            ]),
            from: from.to_string(),
        })
    }
}

impl Orthophoto {
    /// Opens a raster and reads bands 1-3 as RGB. A fourth band is ignored whatever its colour
    /// interpretation says (the default map tags its near-infrared band as alpha). The raster is
    /// read into memory when it fits the map memory budget ([`map_memory_bytes`]), and is
    /// otherwise read window by window as views need it.
    ///
    /// # Errors
    /// Missing or unreadable file, fewer than 3 bands, no CRS, no or degenerate geotransform,
    /// unsupported sample type, a raster the budget says fits but memory does not hold.
    pub fn open(path: &Path, options: &OpenOptions) -> Result<Orthophoto, GeoError> {
        Orthophoto::open_as(path, options, None)
    }

    /// As [`Orthophoto::open`], read window by window whatever its size.
    ///
    /// # Errors
    /// As [`Orthophoto::open`].
    pub fn open_by_windows(path: &Path, options: &OpenOptions) -> Result<Orthophoto, GeoError> {
        Orthophoto::open_as(path, options, Some(true))
    }

    /// Opens by windows when `by_windows` says so, or (`None`) when the budget says the raster
    /// does not fit in memory.
    fn open_as(path: &Path, options: &OpenOptions, by_windows: Option<bool>) -> Result<Orthophoto, GeoError> {
        if !path.exists() {
            return Err(GeoError::NotFound { path: path.to_path_buf() });
        }
        let dataset =
            Dataset::open(path).map_err(|e| GeoError::Open { path: path.to_path_buf(), reason: e.to_string() })?;
        let (width_px, height_px) = dataset.raster_size();
        if width_px == 0 || height_px == 0 {
            return Err(GeoError::Empty { path: path.to_path_buf(), width: width_px, height: height_px });
        }
        let bands = dataset.raster_count();
        if bands < 3 {
            return Err(GeoError::TooFewBands { path: path.to_path_buf(), bands });
        }
        let in_memory_bytes = (width_px * height_px) as f64 * IN_MEMORY_BYTES_PER_PIXEL;
        let by_windows = by_windows.unwrap_or(in_memory_bytes > map_memory_bytes() as f64);
        let georef = read_georef(path, &dataset, options)?;
        let pixels = if by_windows {
            Pixels::Windows(Arc::new(RasterWindows::new(path, dataset, width_px, height_px)?))
        } else {
            let rgb = raster::read_whole(path, &dataset, width_px, height_px)?;
            Pixels::Memory { path: path.to_path_buf(), width: width_px, height: height_px, rgb: Arc::new(rgb) }
        };
        Ok(Orthophoto { path: path.to_path_buf(), georef, given: options.given.clone(), pixels })
    }

    /// A map of pixels made in memory (interleaved RGB, row-major) in a metric CRS with no name,
    /// for synthetic scenes and tests; `None` when `rgb` does not hold `width * height` pixels or
    /// the transform is degenerate.
    pub fn synthetic(
        name: &str,
        map_from_pixel: Affine,
        width: usize,
        height: usize,
        rgb: Vec<u8>,
    ) -> Option<Orthophoto> {
        let georef = Georef {
            crs_wkt: String::new(),
            crs_name: name.to_string(),
            crs_code: None,
            frame: MetricFrame::Projected { metres_per_unit: 1.0 },
            map_from_pixel,
            pixel_from_map: map_from_pixel.inverse()?,
            width_px: width,
            height_px: height,
        };
        let path = PathBuf::from(name);
        (rgb.len() == width * height * 3).then(|| Orthophoto {
            pixels: Pixels::Memory { path: path.clone(), width, height, rgb: Arc::new(rgb) },
            path,
            georef,
            given: None,
        })
    }

    pub fn width_px(&self) -> usize {
        self.georef.width_px
    }

    pub fn height_px(&self) -> usize {
        self.georef.height_px
    }

    /// Where the pixels are, to read windows of them.
    pub fn pixels(&self) -> &Pixels {
        &self.pixels
    }
}

/// A raster's width and height in pixels, whatever its georeference.
///
/// # Errors
/// A missing or unreadable file.
pub fn raster_size(path: &Path) -> Result<(usize, usize), GeoError> {
    if !path.exists() {
        return Err(GeoError::NotFound { path: path.to_path_buf() });
    }
    let dataset =
        Dataset::open(path).map_err(|e| GeoError::Open { path: path.to_path_buf(), reason: e.to_string() })?;
    Ok(dataset.raster_size())
}

fn read_georef(path: &Path, dataset: &Dataset, options: &OpenOptions) -> Result<Georef, GeoError> {
    let (width_px, height_px) = dataset.raster_size();
    let given_crs = options.given.as_ref().map(|g| g.crs.clone());
    let srs = match given_crs.as_ref().or(options.crs_override.as_ref()) {
        Some(definition) => SpatialRef::from_definition(definition).map_err(|e| GeoError::BadCrs {
            path: path.to_path_buf(),
            crs: definition.clone(),
            reason: e.to_string(),
        })?,
        None => dataset.spatial_ref().map_err(|_| GeoError::NoCrs { path: path.to_path_buf() })?,
    };
    let crs_wkt = srs.to_wkt().map_err(|e| GeoError::BadCrs {
        path: path.to_path_buf(),
        crs: srs.name().unwrap_or_default(),
        reason: e.to_string(),
    })?;
    if crs_wkt.trim().is_empty() {
        return Err(GeoError::NoCrs { path: path.to_path_buf() });
    }
    let crs_name = srs.name().unwrap_or_else(|| "unnamed".to_string());
    let crs_code = srs.auth_name().and_then(|auth| srs.auth_code().ok().map(|code| format!("{auth}:{code}")));

    let transform = match &options.given {
        Some(given) => given.native_from_pixel.0,
        None => dataset.geo_transform().map_err(|_| GeoError::NoGeotransform { path: path.to_path_buf() })?,
    };
    if transform == [0.0, 1.0, 0.0, 0.0, 0.0, 1.0] {
        return Err(GeoError::NoGeotransform { path: path.to_path_buf() });
    }
    let native_from_pixel = Affine(transform);
    if native_from_pixel.inverse().is_none() {
        return Err(GeoError::DegenerateTransform { path: path.to_path_buf(), transform });
    }

    let frame = if srs.is_geographic() {
        let (lon0, lat0) = native_from_pixel.apply(width_px as f64 / 2.0, height_px as f64 / 2.0);
        if !(-90.0..=90.0).contains(&lat0) || !(-540.0..=540.0).contains(&lon0) {
            return Err(GeoError::BadCrs {
                path: path.to_path_buf(),
                crs: crs_name,
                reason: format!("geographic raster centred at lat {lat0}, lon {lon0}"),
            });
        }
        MetricFrame::LocalTangent { lat0_deg: lat0, lon0_deg: lon0 }
    } else if srs.is_projected() || srs.is_local() {
        let k = srs.linear_units();
        if !(k.is_finite() && k > 0.0) {
            return Err(GeoError::BadCrs {
                path: path.to_path_buf(),
                crs: crs_name,
                reason: format!("linear unit of {k} m"),
            });
        }
        MetricFrame::Projected { metres_per_unit: k }
    } else {
        return Err(GeoError::BadCrs {
            path: path.to_path_buf(),
            crs: crs_name,
            reason: "neither projected nor geographic".to_string(),
        });
    };
    let map_from_pixel = frame.map_from_native().compose(&native_from_pixel);
    let pixel_from_map =
        map_from_pixel.inverse().ok_or(GeoError::DegenerateTransform { path: path.to_path_buf(), transform })?;
    Ok(Georef { crs_wkt, crs_name, crs_code, frame, map_from_pixel, pixel_from_map, width_px, height_px })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sample_grid_takes_every_step_th_pixel_up_to_the_last_column_and_row() {
        // 10 x 7 px, every pixel's value its index: a step of 3 takes columns 0, 3, 6, 9.
        let rgb: Vec<u8> = (0..70u8).flat_map(|i| [i, i, 200 - i]).collect();
        let map = Orthophoto::synthetic("grid", Affine([0.0, 1.0, 0.0, 7.0, 0.0, -1.0]), 10, 7, rgb).unwrap();
        let grid = map.pixels().sample_grid(3, 4, 3).unwrap();
        let want: Vec<u8> =
            [0usize, 3, 6].iter().flat_map(|r| [0usize, 3, 6, 9].map(move |c| (r * 10 + c) as u8)).collect();
        assert_eq!(grid.chunks(3).map(|px| px[0]).collect::<Vec<_>>(), want);
        assert!(grid.chunks(3).all(|px| px[1] == px[0] && px[2] == 200 - px[0]));
        assert!(matches!(map.pixels().sample_grid(3, 5, 3), Err(GeoError::BadWindow { .. })));
    }

    #[test]
    fn affine_inverse_round_trips() {
        let a = Affine([326356.0, 4.0013, 0.2, 4318980.0, 0.1, -4.0016]);
        let inv = a.inverse().unwrap();
        let (x, y) = a.apply(123.5, 987.25);
        let (c, r) = inv.apply(x, y);
        assert!((c - 123.5).abs() < 1e-6 && (r - 987.25).abs() < 1e-6);
        let id = inv.compose(&a);
        for (got, want) in id.0.iter().zip([0.0, 1.0, 0.0, 0.0, 0.0, 1.0]) {
            assert!((got - want).abs() < 1e-6, "{:?}", id.0);
        }
    }

    #[test]
    fn bearing_follows_counter_clockwise_from_east() {
        let o = MapPoint::new(0.0, 0.0);
        assert!((o.bearing_to_deg(MapPoint::new(1.0, 0.0)) - 0.0).abs() < 1e-12);
        assert!((o.bearing_to_deg(MapPoint::new(0.0, 1.0)) - 90.0).abs() < 1e-12);
        assert!((o.bearing_to_deg(MapPoint::new(-1.0, 0.0)) - 180.0).abs() < 1e-12);
        let p = o.offset(90.0, 30.0);
        assert!(p.x_m.abs() < 1e-9 && (p.y_m - 30.0).abs() < 1e-9);
    }
}
