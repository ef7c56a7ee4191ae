//! Sets of rollouts kept on disk, so that no set is flown twice.
//!
//! Each DAgger iteration trains on the rollouts of every earlier iteration's navigator, and the
//! chain then scores every navigator by its rollouts; a set depends only on what it is flown
//! with (the pilot's model files, the dataset, the backbone, the rollout options, the seed and
//! the pilot's stream base), so it is flown once and read back after. A set is one file,
//! `CACHE/rollouts/<sha256 of its description>.bin`, in the feature cache of its backbone:
//!
//! - `ROLLOUTS` and the format version (u32), the feature width (u32), the description's
//!   length (u64) and the description (JSON, compared on reading), the rollout count (u64);
//! - per rollout: route id (i32), how it ended (u8), closest approach (f64), frame count (u32),
//!   then per frame the dead-reckoned and true positions and the oracle's heading (5 f64), the
//!   class and next class (2 i32) and the features (`width` f32);
//! - the sha256 of everything before it.
//!
//! All little-endian. A file that does not read back whole and checked is a miss: the set is
//! flown again and the file replaced (written under a temporary name, then renamed).
//! [`FORMAT`] changes whenever what a rollout records or how it flies changes, so that sets
//! flown by other code are not read as these.

use std::path::{Path, PathBuf};

use sha2::{Digest, Sha256};

use super::rollouts::{ExpertFrame, Rollout, RolloutEnd};
use crate::geo::MapPoint;

/// The version of the file format and of the flights it holds.
pub const FORMAT: u32 = 1;
const MAGIC: &[u8; 8] = b"ROLLOUTS";

/// The rollout sets of one backbone's feature cache.
pub struct RolloutCache {
    dir: PathBuf,
    width: usize,
}

impl RolloutCache {
    /// The sets kept beside the features in `feature_cache` (of `width`-long features).
    pub fn new(feature_cache: &Path, width: usize) -> RolloutCache {
        RolloutCache { dir: feature_cache.join("rollouts"), width }
    }

    /// Where the set of `description` is kept.
    pub fn path(&self, description: &str) -> PathBuf {
        let key: String = Sha256::digest(description.as_bytes()).iter().map(|b| format!("{b:02x}")).collect();
        self.dir.join(format!("{key}.bin"))
    }

    /// The set flown with `description`, if it is kept and reads back whole.
    pub fn read(&self, description: &str) -> Option<Vec<Rollout>> {
        let bytes = std::fs::read(self.path(description)).ok()?;
        decode(&bytes, description, self.width)
    }

    /// Keeps a set flown with `description`.
    ///
    /// # Errors
    /// The folder or the file cannot be written (the message names it).
    pub fn write(&self, description: &str, rollouts: &[Rollout]) -> Result<(), String> {
        let path = self.path(description);
        std::fs::create_dir_all(&self.dir).map_err(|e| format!("{}: {e}", self.dir.display()))?;
        let partial = path.with_extension(format!("partial-{}", std::process::id()));
        std::fs::write(&partial, encode(rollouts, description, self.width))
            .and_then(|()| std::fs::rename(&partial, &path))
            .map_err(|e| {
                let _ = std::fs::remove_file(&partial);
                format!("{}: {e}", path.display())
            })
    }
}

fn encode(rollouts: &[Rollout], description: &str, width: usize) -> Vec<u8> {
    let frames: usize = rollouts.iter().map(|r| r.frames.len()).sum();
    let mut out = Vec::with_capacity(64 + description.len() + rollouts.len() * 17 + frames * (48 + 4 * width));
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&FORMAT.to_le_bytes());
    out.extend_from_slice(&(width as u32).to_le_bytes());
    out.extend_from_slice(&(description.len() as u64).to_le_bytes());
    out.extend_from_slice(description.as_bytes());
    out.extend_from_slice(&(rollouts.len() as u64).to_le_bytes());
    body(rollouts, true, &mut |bytes| out.extend_from_slice(bytes));
    let digest = Sha256::digest(&out);
    out.extend_from_slice(&digest);
    out
}

/// The rollouts as the file holds them, field by field into `sink`; the frames' features
/// only `with_features`.
fn body(rollouts: &[Rollout], with_features: bool, sink: &mut dyn FnMut(&[u8])) {
    let mut bytes = Vec::new();
    for rollout in rollouts {
        sink(&rollout.route_id.to_le_bytes());
        sink(&[rollout.end.code()]);
        sink(&rollout.closest_m.to_le_bytes());
        sink(&(rollout.frames.len() as u32).to_le_bytes());
        for frame in &rollout.frames {
            for v in [frame.position_dr.x_m, frame.position_dr.y_m, frame.truth.x_m, frame.truth.y_m] {
                sink(&v.to_le_bytes());
            }
            sink(&frame.expert_heading_deg.to_le_bytes());
            sink(&frame.class_id.to_le_bytes());
            sink(&frame.next_class_id.to_le_bytes());
            if with_features {
                bytes.clear();
                bytes.extend(frame.features.iter().flat_map(|v| v.to_le_bytes()));
                sink(&bytes);
            }
        }
    }
}

fn hex_sha256(rollouts: &[Rollout], with_features: bool) -> String {
    let mut hasher = Sha256::new();
    hasher.update((rollouts.len() as u64).to_le_bytes());
    body(rollouts, with_features, &mut |bytes| hasher.update(bytes));
    hasher.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

/// The sha256 of a set's rollouts as its file holds them (every field of every rollout and
/// frame, features included; not the description): equal digests, the same flights and frames.
pub fn digest(rollouts: &[Rollout]) -> String {
    hex_sha256(rollouts, true)
}

/// The sha256 of what the simulator flew (routes, endings, closest approaches, positions,
/// headings and classes), without the frames' features. An expert's flights do not depend on
/// the features, so this digest is the same on every CPU, where the features' last bits
/// depend on which kernels the CPU runs (AVX2 and FMA, or the portable ones).
pub fn flights_digest(rollouts: &[Rollout]) -> String {
    hex_sha256(rollouts, false)
}

/// Reads fixed-size fields off the front of a byte slice; `None` once it runs out.
struct Reader<'a>(&'a [u8]);

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Option<&'a [u8]> {
        if self.0.len() < n {
            return None;
        }
        let (head, rest) = self.0.split_at(n);
        self.0 = rest;
        Some(head)
    }
    fn array<const N: usize>(&mut self) -> Option<[u8; N]> {
        self.take(N)?.try_into().ok()
    }
    fn u32(&mut self) -> Option<u32> {
        self.array().map(u32::from_le_bytes)
    }
    fn u64(&mut self) -> Option<u64> {
        self.array().map(u64::from_le_bytes)
    }
    fn i32(&mut self) -> Option<i32> {
        self.array().map(i32::from_le_bytes)
    }
    fn f64(&mut self) -> Option<f64> {
        self.array().map(f64::from_le_bytes)
    }
}

fn decode(bytes: &[u8], description: &str, width: usize) -> Option<Vec<Rollout>> {
    let (body, digest) = bytes.split_at_checked(bytes.len().checked_sub(32)?)?;
    if Sha256::digest(body).as_slice() != digest {
        return None;
    }
    let mut r = Reader(body);
    if r.take(MAGIC.len())? != MAGIC || r.u32()? != FORMAT || r.u32()? as usize != width {
        return None;
    }
    let length = usize::try_from(r.u64()?).ok()?;
    if r.take(length)? != description.as_bytes() {
        return None;
    }
    let count = usize::try_from(r.u64()?).ok()?;
    // Every rollout takes at least 17 bytes: a count past what is left is not believed.
    let mut rollouts = Vec::with_capacity(count.min(r.0.len() / 17));
    let frame_bytes = 48 + 4 * width;
    for _ in 0..count {
        let route_id = r.i32()?;
        let end = RolloutEnd::from_code(r.take(1)?[0])?;
        let closest_m = r.f64()?;
        let n = r.u32()? as usize;
        if n.checked_mul(frame_bytes)? > r.0.len() {
            return None;
        }
        let mut frames = Vec::with_capacity(n);
        for _ in 0..n {
            let position_dr = MapPoint::new(r.f64()?, r.f64()?);
            let truth = MapPoint::new(r.f64()?, r.f64()?);
            let expert_heading_deg = r.f64()?;
            let (class_id, next_class_id) = (r.i32()?, r.i32()?);
            let features =
                r.take(4 * width)?.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
            frames.push(ExpertFrame { features, position_dr, truth, expert_heading_deg, class_id, next_class_id });
        }
        rollouts.push(Rollout { route_id, frames, end, closest_m });
    }
    r.0.is_empty().then_some(rollouts)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(width: usize) -> Vec<Rollout> {
        let frame = |k: usize| ExpertFrame {
            features: (0..width).map(|i| (i * 7 + k) as f32 * 0.25 - 3.0).collect(),
            position_dr: MapPoint::new(10.0 + k as f64, -4.5),
            truth: MapPoint::new(11.25, -4.0 - k as f64),
            expert_heading_deg: -170.5 + k as f64,
            class_id: k as i32,
            next_class_id: 99 - k as i32,
        };
        vec![
            Rollout { route_id: 3, frames: (0..4).map(frame).collect(), end: RolloutEnd::Reached, closest_m: 12.5 },
            Rollout { route_id: 8, frames: Vec::new(), end: RolloutEnd::LeftMap, closest_m: f64::INFINITY },
            Rollout { route_id: 9, frames: vec![frame(9)], end: RolloutEnd::LeftCorridor, closest_m: 301.0 },
        ]
    }

    fn same(a: &[Rollout], b: &[Rollout]) -> bool {
        a.len() == b.len()
            && a.iter().zip(b).all(|(x, y)| {
                (x.route_id, x.end, x.closest_m.to_bits(), x.frames.len())
                    == (y.route_id, y.end, y.closest_m.to_bits(), y.frames.len())
                    && x.frames.iter().zip(&y.frames).all(|(f, g)| {
                        f.features == g.features
                            && (f.position_dr, f.truth, f.class_id, f.next_class_id)
                                == (g.position_dr, g.truth, g.class_id, g.next_class_id)
                            && f.expert_heading_deg.to_bits() == g.expert_heading_deg.to_bits()
                    })
            })
    }

    #[test]
    fn a_set_reads_back_as_written() {
        let dir = tempfile::tempdir().unwrap();
        let cache = RolloutCache::new(dir.path(), 5);
        let set = sample(5);
        assert!(cache.read("set a").is_none());
        cache.write("set a", &set).unwrap();
        assert!(same(&cache.read("set a").unwrap(), &set));
        // Another description is another file, and a miss.
        assert!(cache.read("set b").is_none());
        assert_ne!(cache.path("set a"), cache.path("set b"));
    }

    #[test]
    fn a_damaged_file_is_a_miss() {
        let dir = tempfile::tempdir().unwrap();
        let cache = RolloutCache::new(dir.path(), 5);
        cache.write("set", &sample(5)).unwrap();
        let path = cache.path("set");
        let whole = std::fs::read(&path).unwrap();
        for cut in [0, 7, 40, whole.len() / 2, whole.len() - 1] {
            std::fs::write(&path, &whole[..cut]).unwrap();
            assert!(cache.read("set").is_none(), "cut at {cut}");
        }
        let mut flipped = whole.clone();
        flipped[whole.len() / 2] ^= 1;
        std::fs::write(&path, &flipped).unwrap();
        assert!(cache.read("set").is_none(), "a flipped bit");
        // Of another width or another description with the same name: refused too.
        std::fs::write(&path, &whole).unwrap();
        assert!(RolloutCache::new(dir.path(), 6).read("set").is_none());
        std::fs::write(cache.path("other"), &whole).unwrap();
        assert!(cache.read("other").is_none());
        assert!(cache.read("set").is_some());
    }

    #[test]
    fn the_digests_see_every_field_and_the_flights_digest_no_feature() {
        let set = sample(5);
        let (all, flights) = (digest(&set), flights_digest(&set));
        assert_ne!(all, flights);
        // Read back, the same digests.
        let dir = tempfile::tempdir().unwrap();
        let cache = RolloutCache::new(dir.path(), 5);
        cache.write("set", &set).unwrap();
        assert_eq!(digest(&cache.read("set").unwrap()), all);
        let edits: [fn(&mut Vec<Rollout>); 9] = [
            |s| s[0].route_id += 1,
            |s| s[1].end = RolloutEnd::StepLimit,
            |s| s[2].closest_m += 1e-9,
            |s| s[0].frames[1].position_dr.x_m += 1e-9,
            |s| s[0].frames[1].truth.y_m -= 1e-9,
            |s| s[0].frames[2].expert_heading_deg += 1e-9,
            |s| s[0].frames[3].class_id += 1,
            |s| s[2].frames[0].next_class_id -= 1,
            |s| {
                s[0].frames.pop();
            },
        ];
        for (n, edit) in edits.iter().enumerate() {
            let mut changed = sample(5);
            edit(&mut changed);
            assert_ne!(digest(&changed), all, "edit {n}");
            assert_ne!(flights_digest(&changed), flights, "edit {n}");
        }
        // A feature's last bit: the full digest only.
        let mut changed = sample(5);
        changed[0].frames[0].features[4] = f32::from_bits(changed[0].frames[0].features[4].to_bits() ^ 1);
        assert_ne!(digest(&changed), all);
        assert_eq!(flights_digest(&changed), flights);
        // A rollout moved to another place in the set.
        let mut moved = sample(5);
        moved.swap(0, 2);
        assert_ne!(digest(&moved), all);
    }
}
