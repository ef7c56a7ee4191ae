//! The pixels of an orthophoto, held one of two ways: the whole RGB raster in memory, for maps
//! that fit the map memory budget, or read window by window through GDAL on demand, for maps
//! that do not (a county mosaic, a VRT over hundreds of tiles). Both give the same bytes for the
//! same window, so everything rendered from them is byte-identical.
//!
//! The budget is process-wide (`--map-cache-mb`): it decides which way a map is held, and it
//! bounds the tile cache that `camera` keeps over windowed maps. By default it is a quarter of
//! the memory this process may use (the least of the machine's memory, the cgroup limit and the
//! address-space limit), so a 2 GB limit gives a 512 MB budget.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex, Once, OnceLock};

use gdal::raster::{GdalDataType, RasterBand};
use gdal::Dataset;

use super::GeoError;

/// Bytes per pixel of a map held in memory: RGB (3) plus the renderer's packed mip pyramid
/// (4 for the base level, a third more for the levels above it).
pub const IN_MEMORY_BYTES_PER_PIXEL: f64 = 3.0 + 4.0 * 4.0 / 3.0;

/// The budget when none is set, as a share of the memory this process may use.
const DEFAULT_SHARE: u64 = 4;

/// Rows read at a time when a windowed map's sample range is scanned.
const SCAN_ROWS: usize = 256;

/// 0 when unset (the default share applies).
static BUDGET_BYTES: AtomicU64 = AtomicU64::new(0);
static GDAL_CACHE: Once = Once::new();
static USABLE: OnceLock<u64> = OnceLock::new();

/// Sets the process's map memory budget, in MiB. Call it before opening maps: a map keeps the
/// way it was opened.
pub fn set_map_memory_mb(mb: u64) {
    BUDGET_BYTES.store(mb.saturating_mul(1 << 20).max(1), Ordering::Relaxed);
}

/// The map memory budget in bytes: the one set, or a quarter of the memory this process may use.
pub fn map_memory_bytes() -> u64 {
    match BUDGET_BYTES.load(Ordering::Relaxed) {
        0 => *USABLE.get_or_init(usable_memory_bytes) / DEFAULT_SHARE,
        set => set,
    }
}

/// The memory this process may use: the least of physical memory, the cgroup's `memory.max`
/// and the address-space limit (`ulimit -v`); 4 GiB when none can be read.
pub fn usable_memory_bytes() -> u64 {
    let physical = std::fs::read_to_string("/proc/meminfo").ok().and_then(|text| {
        let line = text.lines().find(|l| l.starts_with("MemTotal:"))?;
        let kib: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
        Some(kib * 1024)
    });
    let cgroup = std::fs::read_to_string("/sys/fs/cgroup/memory.max").ok().and_then(|t| t.trim().parse::<u64>().ok());
    let mut limit = libc::rlimit { rlim_cur: 0, rlim_max: 0 };
    // SAFETY: getrlimit writes one rlimit struct, which `limit` is.
    let address_space = (unsafe { libc::getrlimit(libc::RLIMIT_AS, &mut limit) } == 0
        && limit.rlim_cur != libc::RLIM_INFINITY)
        .then_some(limit.rlim_cur);
    [physical, cgroup, address_space].into_iter().flatten().min().unwrap_or(4 << 30)
}

/// Gives GDAL's own block cache a share of the budget (an eighth, 16-256 MiB) unless the
/// environment sets `GDAL_CACHEMAX`. GDAL's default, 5 % of physical memory, would otherwise
/// grow beside the tile cache past a tight limit. It takes effect before GDAL's first read.
fn configure_gdal_cache() {
    GDAL_CACHE.call_once(|| {
        if std::env::var_os("GDAL_CACHEMAX").is_none() {
            let mib = ((map_memory_bytes() / 8) >> 20).clamp(16, 256);
            // A refused option leaves GDAL's default, which only costs memory.
            let _ = gdal::config::set_config_option("GDAL_CACHEMAX", &mib.to_string());
        }
    });
}

/// How a band's samples become 8-bit: as they are, or stretched linearly from the band's range
/// of finite values to 0-255 (the usual display of 16-bit and float data).
#[derive(Debug, Clone, Copy, PartialEq)]
enum Samples {
    Bytes,
    Stretched { lo: f32, scale: f32 },
}

impl Samples {
    fn stretch(lo: f32, hi: f32) -> Samples {
        Samples::Stretched { lo, scale: if hi > lo { 255.0 / (hi - lo) } else { 0.0 } }
    }

    fn to_byte(self, v: f32) -> u8 {
        match self {
            Samples::Bytes => v as u8,
            Samples::Stretched { lo, scale } => {
                if v.is_finite() {
                    ((v - lo) * scale).round().clamp(0.0, 255.0) as u8
                } else {
                    0
                }
            }
        }
    }
}

/// Whether a band is read as bytes or stretched from floats; an error for other types.
fn band_kind(path: &Path, band_index: usize, band: &RasterBand) -> Result<bool, GeoError> {
    match band.band_type() {
        GdalDataType::UInt8 => Ok(true),
        GdalDataType::UInt16 | GdalDataType::Int16 | GdalDataType::Float32 | GdalDataType::Float64 => Ok(false),
        other => Err(GeoError::UnsupportedDataType {
            path: path.to_path_buf(),
            band: band_index,
            data_type: format!("{other:?}"),
        }),
    }
}

fn finite_range(values: &[f32], (lo, hi): (f32, f32)) -> (f32, f32) {
    values.iter().filter(|v| v.is_finite()).fold((lo, hi), |(lo, hi), &v| (lo.min(v), hi.max(v)))
}

/// A rectangle of pixels: top-left column and row, width and height.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Window {
    pub col: usize,
    pub row: usize,
    pub width: usize,
    pub height: usize,
}

impl Window {
    fn area(&self) -> usize {
        self.width * self.height
    }
}

/// Writes one band's samples, made 8-bit, into channel `channel` of an interleaved RGB buffer.
fn put_channel<T: Copy + Into<f64>>(out: &mut [u8], channel: usize, plane: &[T], samples: Samples) {
    for (px, value) in out.chunks_exact_mut(3).zip(plane) {
        px[channel] = match samples {
            Samples::Bytes => (*value).into() as u8,
            Samples::Stretched { .. } => samples.to_byte((*value).into() as f32),
        };
    }
}

/// Reads one band's window into its channel (`band_index - 1`) of an interleaved RGB buffer.
fn read_band_window(
    path: &Path,
    band: &RasterBand,
    band_index: usize,
    samples: Samples,
    window: Window,
    out: &mut [u8],
) -> Result<(), GeoError> {
    let read_err = |e: gdal::errors::GdalError| GeoError::ReadBand {
        path: path.to_path_buf(),
        band: band_index,
        reason: e.to_string(),
    };
    let offset = (window.col as isize, window.row as isize);
    let size = (window.width, window.height);
    match samples {
        Samples::Bytes => {
            let mut plane = vec![0u8; window.area()];
            band.read_into_slice::<u8>(offset, size, size, &mut plane, None).map_err(read_err)?;
            put_channel(out, band_index - 1, &plane, samples);
        }
        Samples::Stretched { .. } => {
            let mut plane = vec![0f32; window.area()];
            band.read_into_slice::<f32>(offset, size, size, &mut plane, None).map_err(read_err)?;
            put_channel(out, band_index - 1, &plane, samples);
        }
    }
    Ok(())
}

/// Reads bands 1-3 of the whole raster into memory, refusing clearly (rather than aborting) when
/// the allocation fails.
pub(super) fn read_whole(path: &Path, dataset: &Dataset, width: usize, height: usize) -> Result<Vec<u8>, GeoError> {
    configure_gdal_cache();
    let pixels = width * height;
    let mut rgb = Vec::new();
    rgb.try_reserve_exact(pixels * 3)
        .map_err(|_| GeoError::OutOfMemory { path: path.to_path_buf(), mib: (pixels * 3) as u64 >> 20 })?;
    rgb.resize(pixels * 3, 0);
    let whole = Window { col: 0, row: 0, width, height };
    for band_index in 1..=3 {
        let band = dataset.rasterband(band_index).map_err(|e| GeoError::ReadBand {
            path: path.to_path_buf(),
            band: band_index,
            reason: e.to_string(),
        })?;
        if band_kind(path, band_index, &band)? {
            read_band_window(path, &band, band_index, Samples::Bytes, whole, &mut rgb)?;
        } else {
            // Stretched over the whole band's range, as the windowed path scans it.
            let mut plane = vec![0f32; pixels];
            band.read_into_slice::<f32>((0, 0), (width, height), (width, height), &mut plane, None).map_err(|e| {
                GeoError::ReadBand { path: path.to_path_buf(), band: band_index, reason: e.to_string() }
            })?;
            let (lo, hi) = finite_range(&plane, (f32::INFINITY, f32::NEG_INFINITY));
            put_channel(&mut rgb, band_index - 1, &plane, Samples::stretch(lo, hi));
        }
    }
    Ok(rgb)
}

/// A raster read window by window through GDAL. One dataset handle behind a lock: GDAL handles
/// are not shared between threads, and the tile cache above it makes reads rare.
pub struct RasterWindows {
    path: PathBuf,
    dataset: Mutex<Dataset>,
    width: usize,
    height: usize,
    samples: [Samples; 3],
}

impl std::fmt::Debug for RasterWindows {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RasterWindows").field("path", &self.path).field("size", &(self.width, self.height)).finish()
    }
}

impl RasterWindows {
    /// Wraps an open raster. A band that is stretched has its range scanned once, in strips,
    /// so its bytes equal the in-memory path's.
    pub(super) fn new(path: &Path, dataset: Dataset, width: usize, height: usize) -> Result<RasterWindows, GeoError> {
        configure_gdal_cache();
        let mut samples = [Samples::Bytes; 3];
        for (channel, slot) in samples.iter_mut().enumerate() {
            let band_index = channel + 1;
            let read_err = |e: gdal::errors::GdalError| GeoError::ReadBand {
                path: path.to_path_buf(),
                band: band_index,
                reason: e.to_string(),
            };
            let band = dataset.rasterband(band_index).map_err(read_err)?;
            if band_kind(path, band_index, &band)? {
                continue;
            }
            let mut range = (f32::INFINITY, f32::NEG_INFINITY);
            let mut plane = Vec::new();
            for row in (0..height).step_by(SCAN_ROWS) {
                let rows = SCAN_ROWS.min(height - row);
                plane.resize(width * rows, 0f32);
                band.read_into_slice::<f32>((0, row as isize), (width, rows), (width, rows), &mut plane, None)
                    .map_err(read_err)?;
                range = finite_range(&plane, range);
            }
            *slot = Samples::stretch(range.0, range.1);
        }
        Ok(RasterWindows { path: path.to_path_buf(), dataset: Mutex::new(dataset), width, height, samples })
    }

    /// Reads a window of bands 1-3 as interleaved RGB into `out` (`3 * width * height` bytes).
    ///
    /// # Errors
    /// A window off the raster, a buffer of the wrong size, or a failed GDAL read.
    pub fn read_rgb(&self, window: Window, out: &mut [u8]) -> Result<(), GeoError> {
        check_window(&self.path, window, self.width, self.height, out.len())?;
        // A panic while the lock was held left no partial state behind: reads do not mutate it.
        let dataset = self.dataset.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
        for (channel, samples) in self.samples.iter().enumerate() {
            let band_index = channel + 1;
            let band = dataset.rasterband(band_index).map_err(|e| GeoError::ReadBand {
                path: self.path.clone(),
                band: band_index,
                reason: e.to_string(),
            })?;
            read_band_window(&self.path, &band, band_index, *samples, window, out)?;
        }
        Ok(())
    }
}

fn check_window(path: &Path, window: Window, width: usize, height: usize, got: usize) -> Result<(), GeoError> {
    if window.width == 0
        || window.height == 0
        || window.col + window.width > width
        || window.row + window.height > height
        || got != window.area() * 3
    {
        return Err(GeoError::BadWindow { path: path.to_path_buf(), window, width, height, bytes: got });
    }
    Ok(())
}

/// Where an orthophoto's pixels are. Cheap to clone: both ways share the pixels.
#[derive(Debug, Clone)]
pub enum Pixels {
    /// Interleaved RGB, row-major, `width * height * 3` bytes.
    Memory { path: PathBuf, width: usize, height: usize, rgb: Arc<Vec<u8>> },
    /// Read window by window through GDAL.
    Windows(Arc<RasterWindows>),
}

impl Pixels {
    pub fn size(&self) -> (usize, usize) {
        match self {
            Pixels::Memory { width, height, .. } => (*width, *height),
            Pixels::Windows(raster) => (raster.width, raster.height),
        }
    }

    /// Whether the whole raster is in memory.
    pub fn in_memory(&self) -> bool {
        matches!(self, Pixels::Memory { .. })
    }

    /// Reads a window as interleaved RGB into `out` (`3 * width * height` bytes), the same bytes
    /// either way the pixels are held.
    ///
    /// # Errors
    /// A window off the raster, a buffer of the wrong size, or a failed GDAL read.
    pub fn read_rgb(&self, window: Window, out: &mut [u8]) -> Result<(), GeoError> {
        match self {
            Pixels::Memory { path, width, height, rgb } => {
                check_window(path, window, *width, *height, out.len())?;
                let row_bytes = window.width * 3;
                for (r, dst) in out.chunks_exact_mut(row_bytes).enumerate() {
                    let start = ((window.row + r) * width + window.col) * 3;
                    dst.copy_from_slice(&rgb[start..start + row_bytes]);
                }
                Ok(())
            }
            Pixels::Windows(raster) => raster.read_rgb(window, out),
        }
    }

    /// The pixels at `(x * step, y * step)` for `x < cols`, `y < rows`, as interleaved RGB: a
    /// reduced view of the map that reads one source row per output row.
    ///
    /// # Errors
    /// A grid that leaves the raster, or a failed read.
    pub fn sample_grid(&self, step: usize, cols: usize, rows: usize) -> Result<Vec<u8>, GeoError> {
        let (width, height) = self.size();
        let last = |n: usize| n.saturating_sub(1) * step;
        if step == 0 || cols == 0 || rows == 0 || last(cols) >= width || last(rows) >= height {
            return Err(GeoError::BadWindow {
                path: self.path().to_path_buf(),
                window: Window { col: 0, row: 0, width: last(cols) + 1, height: last(rows) + 1 },
                width,
                height,
                bytes: cols * rows * 3,
            });
        }
        let mut out = vec![0u8; cols * rows * 3];
        let mut line = vec![0u8; width * 3];
        for (y, dst) in out.chunks_exact_mut(cols * 3).enumerate() {
            self.read_rgb(Window { col: 0, row: y * step, width, height: 1 }, &mut line)?;
            for (px, source) in dst.chunks_exact_mut(3).zip(line.chunks(3 * step)) {
                px.copy_from_slice(&source[..3]);
            }
        }
        Ok(out)
    }

    /// The raster's file.
    pub fn path(&self) -> &Path {
        match self {
            Pixels::Memory { path, .. } => path,
            Pixels::Windows(raster) => &raster.path,
        }
    }
}

/// Writes a GDAL VRT that tiles `source` `nx` times across and `ny` times down, georeferenced
/// as the source extended east and south: a mosaic of any size from one small raster, to test
/// and measure maps larger than memory without new data. Written to a temporary name, then
/// renamed.
///
/// # Errors
/// An unreadable source, or a failed write.
pub fn write_mosaic_vrt(source: &Path, nx: usize, ny: usize, out: &Path) -> Result<(), GeoError> {
    if !source.exists() {
        return Err(GeoError::NotFound { path: source.to_path_buf() });
    }
    let open_err = |e: gdal::errors::GdalError| GeoError::Open { path: source.to_path_buf(), reason: e.to_string() };
    let dataset = Dataset::open(source).map_err(open_err)?;
    let (width, height) = dataset.raster_size();
    let transform = dataset.geo_transform().map_err(|_| GeoError::NoGeotransform { path: source.to_path_buf() })?;
    let wkt = dataset
        .spatial_ref()
        .and_then(|srs| srs.to_wkt())
        .map_err(|_| GeoError::NoCrs { path: source.to_path_buf() })?;
    let absolute = std::fs::canonicalize(source)
        .map_err(|e| GeoError::Open { path: source.to_path_buf(), reason: e.to_string() })?;
    let escape = |s: &str| s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;");
    let file = escape(&absolute.to_string_lossy());
    let mut xml = format!(
        "<VRTDataset rasterXSize=\"{}\" rasterYSize=\"{}\">\n  <SRS>{}</SRS>\n  <GeoTransform>{}</GeoTransform>\n",
        width * nx,
        height * ny,
        escape(&wkt),
        transform.iter().map(|v| format!("{v:.17e}")).collect::<Vec<_>>().join(", ")
    );
    for band_index in 1..=3usize {
        let band = dataset.rasterband(band_index).map_err(open_err)?;
        let data_type = match band.band_type() {
            GdalDataType::UInt8 => "Byte",
            GdalDataType::UInt16 => "UInt16",
            GdalDataType::Int16 => "Int16",
            GdalDataType::Float32 => "Float32",
            GdalDataType::Float64 => "Float64",
            other => {
                return Err(GeoError::UnsupportedDataType {
                    path: source.to_path_buf(),
                    band: band_index,
                    data_type: format!("{other:?}"),
                })
            }
        };
        xml += &format!("  <VRTRasterBand dataType=\"{data_type}\" band=\"{band_index}\">\n");
        for ty in 0..ny {
            for tx in 0..nx {
                xml += &format!(
                    "    <SimpleSource><SourceFilename relativeToVRT=\"0\">{file}</SourceFilename>\
                     <SourceBand>{band_index}</SourceBand>\
                     <SrcRect xOff=\"0\" yOff=\"0\" xSize=\"{width}\" ySize=\"{height}\"/>\
                     <DstRect xOff=\"{}\" yOff=\"{}\" xSize=\"{width}\" ySize=\"{height}\"/></SimpleSource>\n",
                    tx * width,
                    ty * height
                );
            }
        }
        xml += "  </VRTRasterBand>\n";
    }
    xml += "</VRTDataset>\n";
    let write_err = |e: std::io::Error| GeoError::Write { path: out.to_path_buf(), reason: e.to_string() };
    let staging = out.with_extension("vrt.partial");
    std::fs::write(&staging, xml).map_err(write_err)?;
    std::fs::rename(&staging, out).map_err(write_err)
}
