//! The mip pyramid of a map read window by window: square tiles of every level, made on demand
//! and kept in one process-wide cache bounded by the map memory budget
//! ([`crate::geo::map_memory_bytes`]), least recently used first out.
//!
//! A base-level tile is a window of the raster; a tile above it is the 2x2 box filter of the
//! window of the level below that it covers, which is exactly the pixels the in-memory pyramid
//! filters for it (tiles are aligned on even pixels at every level). So every level, and every
//! view rendered from it, is byte-identical to the in-memory renderer's.

use std::collections::{BTreeMap, HashMap};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, LazyLock, Mutex};

use super::{downsample_pixels, pack, LevelGeom, RenderError};
use crate::geo::{map_memory_bytes, Pixels, Window};

/// Side of a tile, pixels, at every level. Even, so that a tile's parent region is whole tiles.
const TILE_PX: usize = 256;

/// A tile: packed pixels (`0x00BBGGRR`), row-major, its own width as stride.
type Tile = Arc<Vec<u32>>;

/// (pyramid, level, tile column, tile row)
type Key = (u64, usize, usize, usize);

#[derive(Default)]
pub(super) struct TileCache {
    pub(super) entries: HashMap<Key, (Tile, u64)>,
    /// Last use -> key, oldest first.
    pub(super) order: BTreeMap<u64, Key>,
    clock: u64,
    pub(super) bytes: u64,
}

static CACHE: LazyLock<Mutex<TileCache>> = LazyLock::new(|| Mutex::new(TileCache::default()));
static NEXT_PYRAMID: AtomicU64 = AtomicU64::new(1);

fn cache() -> std::sync::MutexGuard<'static, TileCache> {
    // The cache is consistent between statements, so a panic elsewhere leaves it usable.
    CACHE.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

impl TileCache {
    pub(super) fn get(&mut self, key: &Key) -> Option<Tile> {
        self.clock += 1;
        let clock = self.clock;
        let entry = self.entries.get_mut(key)?;
        self.order.remove(&entry.1);
        entry.1 = clock;
        self.order.insert(clock, *key);
        Some(entry.0.clone())
    }

    /// Keeps `tile` (or the copy another thread made first) and evicts the least recently used
    /// tiles beyond `budget` bytes; the newest always stays.
    pub(super) fn insert(&mut self, key: Key, tile: Tile, budget: u64) -> Tile {
        if let Some(existing) = self.get(&key) {
            return existing;
        }
        self.clock += 1;
        self.bytes += tile_bytes(&tile);
        self.entries.insert(key, (tile.clone(), self.clock));
        self.order.insert(self.clock, key);
        while self.bytes > budget && self.order.len() > 1 {
            let Some((_, oldest)) = self.order.pop_first() else { break };
            if let Some((evicted, _)) = self.entries.remove(&oldest) {
                self.bytes -= tile_bytes(&evicted);
            }
        }
        tile
    }

    pub(super) fn forget(&mut self, pyramid: u64) {
        let keys: Vec<Key> = self.entries.keys().filter(|k| k.0 == pyramid).copied().collect();
        for key in keys {
            if let Some((tile, clock)) = self.entries.remove(&key) {
                self.order.remove(&clock);
                self.bytes -= tile_bytes(&tile);
            }
        }
    }
}

fn tile_bytes(tile: &Tile) -> u64 {
    (tile.len() * std::mem::size_of::<u32>()) as u64
}

/// The pyramid of one windowed map.
pub(super) struct Pyramid {
    id: u64,
    source: Pixels,
    levels: Vec<LevelGeom>,
}

impl Drop for Pyramid {
    fn drop(&mut self) {
        cache().forget(self.id);
    }
}

impl Pyramid {
    pub(super) fn new(source: Pixels, levels: Vec<LevelGeom>) -> Pyramid {
        Pyramid { id: NEXT_PYRAMID.fetch_add(1, Ordering::Relaxed), source, levels }
    }

    /// The packed pixels of `rect` at `level`, assembled from its tiles (row-major, stride
    /// `rect.width`). `rect` lies within the level.
    pub(super) fn window(&self, level: usize, rect: Window) -> Result<Vec<u32>, RenderError> {
        // Row by row, each row the concatenation of its tiles' spans: every pixel written once,
        // so the buffer needs no zeroing first.
        let mut out = Vec::with_capacity(rect.width * rect.height);
        let (tx0, ty0) = (rect.col / TILE_PX, rect.row / TILE_PX);
        let (tx1, ty1) = ((rect.col + rect.width - 1) / TILE_PX, (rect.row + rect.height - 1) / TILE_PX);
        for ty in ty0..=ty1 {
            // This band of tiles, with each one's columns inside rect (tile-relative) and width.
            let band = (tx0..=tx1)
                .map(|tx| {
                    let tile_width = self.tile_size(level, tx, ty).0;
                    let c0 = rect.col.max(tx * TILE_PX) - tx * TILE_PX;
                    let c1 = (rect.col + rect.width).min(tx * TILE_PX + tile_width) - tx * TILE_PX;
                    Ok((self.tile(level, tx, ty)?, c0, c1, tile_width))
                })
                .collect::<Result<Vec<_>, RenderError>>()?;
            let r0 = rect.row.max(ty * TILE_PX);
            let r1 = (rect.row + rect.height).min((ty + 1) * TILE_PX);
            for r in r0..r1 {
                let row_in_tile = r - ty * TILE_PX;
                for (tile, c0, c1, tile_width) in &band {
                    out.extend_from_slice(&tile[row_in_tile * tile_width + c0..row_in_tile * tile_width + c1]);
                }
            }
        }
        Ok(out)
    }

    /// Width and height of a tile, smaller at the level's right and bottom edges.
    fn tile_size(&self, level: usize, tx: usize, ty: usize) -> (usize, usize) {
        let geom = &self.levels[level];
        (TILE_PX.min(geom.width - tx * TILE_PX), TILE_PX.min(geom.height - ty * TILE_PX))
    }

    fn tile(&self, level: usize, tx: usize, ty: usize) -> Result<Tile, RenderError> {
        let key = (self.id, level, tx, ty);
        if let Some(tile) = cache().get(&key) {
            return Ok(tile);
        }
        // Made without the lock held: a parent tile fetches its children through the cache,
        // and another thread making the same tile meanwhile only costs time.
        let (width, height) = self.tile_size(level, tx, ty);
        let pixels = if level == 0 {
            let mut rgb = vec![0u8; width * height * 3];
            let window = Window { col: tx * TILE_PX, row: ty * TILE_PX, width, height };
            self.source.read_rgb(window, &mut rgb).map_err(|e| RenderError::Read { reason: e.to_string() })?;
            rgb.chunks_exact(3).map(pack).collect()
        } else {
            let below = Window { col: 2 * tx * TILE_PX, row: 2 * ty * TILE_PX, width: 2 * width, height: 2 * height };
            downsample_pixels(&self.window(level - 1, below)?, below.width, width, height)
        };
        Ok(cache().insert(key, Arc::new(pixels), map_memory_bytes()))
    }
}
