//! Matching by embedding, shared by every matching backend: the embeddings of a route step's
//! candidate set are computed once per run (every flight over the route sees the same set),
//! and a frame's position is that of the most similar candidate or gallery frame (cosine
//! similarity of L2-normalised embeddings; the lowest index wins ties). Also the two built-in
//! reference models of the matching family, on the frozen MobileNetV2 features:
//! - `matcher`: the current frame against the step's candidate set (`--candidates N`), as the
//!   paper's matching baselines;
//! - `retrieval`: the current frame against a gallery of the train split's frames, which needs
//!   no candidate set at all.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use image::RgbImage;

use super::{Answer, Briefing, CandidateSet, Needs, Observation, Policy, PolicyError, PolicyFactory, Ranked};
use crate::geo::MapPoint;
use crate::models::backbone::Frozen;

/// Scales `v` to unit length (a zero vector stays zero).
pub fn normalised(mut v: Vec<f32>) -> Vec<f32> {
    let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    if norm > 0.0 {
        v.iter_mut().for_each(|x| *x /= norm);
    }
    v
}

/// Index of the row of `rows` (each `query.len()` long, normalised) most similar to `query`.
pub fn most_similar(query: &[f32], rows: &[f32]) -> Option<usize> {
    let width = query.len();
    if width == 0 {
        return None;
    }
    let mut best: Option<(f32, usize)> = None;
    for (i, row) in rows.chunks_exact(width).enumerate() {
        let similarity: f32 = row.iter().zip(query).map(|(a, b)| a * b).sum();
        if best.is_none_or(|(s, _)| similarity > s) {
            best = Some((similarity, i));
        }
    }
    best.map(|(_, i)| i)
}

/// How many rows [`SearchRows`] scores at once: one 256-bit vector of `f32`.
const LANES: usize = 8;

/// Normalised rows laid out so that a search scores eight at a time. Each block of eight rows
/// is stored column by column (value `j` of the eight rows side by side), so that one vector
/// lane accumulates one row and adds its products in the same order as [`most_similar`]
/// does: the scores are the same bits, and so is the answer (ties included). Scoring a row
/// alone is bound by the latency of its chain of additions; eight independent chains are
/// bound by memory bandwidth (`benchmark/search_speed.rs`). The layout is made once, when the
/// model is loaded.
pub struct SearchRows {
    width: usize,
    rows: usize,
    /// `rows` rounded up to a multiple of [`LANES`]; the padding rows are zero and never win.
    blocks: Vec<f32>,
}

impl SearchRows {
    /// `rows`: one row of `width` values after another, each [`normalised`] here (as it is
    /// copied, so that a large gallery is not held twice).
    ///
    /// # Errors
    /// A width of zero, or values that are not a whole number of rows.
    pub fn new(rows: &[f32], width: usize) -> Result<SearchRows, String> {
        if width == 0 || rows.len() % width != 0 {
            return Err(format!("{} values are not rows of {width}", rows.len()));
        }
        let count = rows.len() / width;
        let mut blocks = vec![0.0; count.div_ceil(LANES) * LANES * width];
        for (i, row) in rows.chunks_exact(width).enumerate() {
            let block = &mut blocks[(i / LANES) * LANES * width..][..LANES * width];
            for (j, value) in normalised(row.to_vec()).into_iter().enumerate() {
                block[j * LANES + i % LANES] = value;
            }
        }
        Ok(SearchRows { width, rows: count, blocks })
    }

    pub fn len(&self) -> usize {
        self.rows
    }

    pub fn is_empty(&self) -> bool {
        self.rows == 0
    }

    /// As [`most_similar`] over the rows: the index of the row most similar to `query`.
    pub fn most_similar(&self, query: &[f32]) -> Option<usize> {
        let mut best: Option<(f32, usize)> = None;
        self.each_score(query, |i, similarity| {
            if best.is_none_or(|(s, _)| similarity > s) {
                best = Some((similarity, i));
            }
        });
        best.map(|(_, i)| i)
    }

    /// The indices of the `k` rows most similar to `query`, most similar first (ties in row
    /// order, so the first is [`SearchRows::most_similar`]'s); none for a query of another width.
    pub fn ranked(&self, query: &[f32], k: usize) -> Vec<usize> {
        let mut scores = Vec::with_capacity(self.rows);
        self.each_score(query, |_, similarity| scores.push(similarity));
        super::top_k(&scores, k)
    }

    /// As [`SearchRows::ranked`], each index with its similarity.
    pub fn ranked_with_scores(&self, query: &[f32], k: usize) -> Vec<(usize, f32)> {
        let scores = self.scores(query);
        super::top_k(&scores, k).into_iter().map(|i| (i, scores[i])).collect()
    }

    /// The similarity of every row to `query`, in row order (none for a query of another
    /// width).
    pub fn scores(&self, query: &[f32]) -> Vec<f32> {
        let mut scores = Vec::with_capacity(self.rows);
        self.each_score(query, |_, similarity| scores.push(similarity));
        scores
    }

    /// Calls `score(row, similarity)` for every row in order; nothing for a query of another
    /// width.
    fn each_score(&self, query: &[f32], mut score: impl FnMut(usize, f32)) {
        if query.len() != self.width {
            return;
        }
        #[cfg(target_arch = "x86_64")]
        let avx2 = is_x86_feature_detected!("avx2");
        for (b, block) in self.blocks.chunks_exact(LANES * self.width).enumerate() {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: the CPU was checked for AVX2; the function only indexes slices.
            let scores = if avx2 { unsafe { block_scores_avx2(block, query) } } else { block_scores(block, query) };
            #[cfg(not(target_arch = "x86_64"))]
            let scores = block_scores(block, query);
            for (lane, &similarity) in scores.iter().enumerate().take(self.rows - b * LANES) {
                score(b * LANES + lane, similarity);
            }
        }
    }
}

/// The eight rows' dot products with `query`, each summed in column order. Multiplications
/// and additions stay separate (no fused multiply-add), so the sums round as
/// [`most_similar`]'s do.
#[inline(always)]
fn block_scores(block: &[f32], query: &[f32]) -> [f32; LANES] {
    // -0.0, as `Iterator::sum` of floats starts from.
    let mut sums = [-0.0f32; LANES];
    for (column, &q) in block.chunks_exact(LANES).zip(query) {
        for (sum, &value) in sums.iter_mut().zip(column) {
            *sum += value * q;
        }
    }
    sums
}

/// [`block_scores`] compiled for AVX2 (eight lanes in one register); the same bits.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn block_scores_avx2(block: &[f32], query: &[f32]) -> [f32; LANES] {
    block_scores(block, query)
}

/// A candidate set's embeddings, one normalised row per candidate.
type Rows = Arc<Vec<f32>>;

/// Embeddings of candidate sets, keyed by (route, step index), shared by a run's policies.
#[derive(Default)]
pub struct CandidateEmbeddings {
    sets: Mutex<HashMap<(i32, u32), Rows>>,
}

impl CandidateEmbeddings {
    /// The set's embeddings (rows, normalised), computing them with `embed` on first use.
    ///
    /// # Errors
    /// `embed` failed.
    pub fn get_or_embed(
        &self,
        set: &CandidateSet,
        mut embed: impl FnMut(&RgbImage) -> Result<Vec<f32>, PolicyError>,
    ) -> Result<Arc<Vec<f32>>, PolicyError> {
        let key = (set.route_id, set.index);
        if let Some(rows) = self.sets.lock().ok().and_then(|sets| sets.get(&key).cloned()) {
            return Ok(rows);
        }
        let mut rows = Vec::new();
        for candidate in &set.candidates {
            rows.extend(normalised(embed(&candidate.image)?));
        }
        let rows = Arc::new(rows);
        if let Ok(mut sets) = self.sets.lock() {
            sets.insert(key, rows.clone());
        }
        Ok(rows)
    }

    /// The position of the candidate of `set` most similar to `query` (normalised).
    ///
    /// # Errors
    /// `embed` failed, or the set is empty.
    pub fn nearest(
        &self,
        set: &CandidateSet,
        query: &[f32],
        embed: impl FnMut(&RgbImage) -> Result<Vec<f32>, PolicyError>,
    ) -> Result<MapPoint, PolicyError> {
        Ok(self.ranked(set, query, 1, embed)?[0])
    }

    /// The positions of the `k` candidates of `set` most similar to `query`, most similar
    /// first (the first is [`CandidateEmbeddings::nearest`]'s).
    ///
    /// # Errors
    /// As [`CandidateEmbeddings::nearest`].
    pub fn ranked(
        &self,
        set: &CandidateSet,
        query: &[f32],
        k: usize,
        embed: impl FnMut(&RgbImage) -> Result<Vec<f32>, PolicyError>,
    ) -> Result<Vec<MapPoint>, PolicyError> {
        let rows = self.get_or_embed(set, embed)?;
        let width = query.len();
        if width == 0 || set.candidates.is_empty() {
            return Err(PolicyError::Io("empty candidate set".into()));
        }
        // Summed as `most_similar` sums, so the first is its answer, ties included.
        let scores: Vec<f32> =
            rows.chunks_exact(width).map(|row| row.iter().zip(query).map(|(a, b)| a * b).sum()).collect();
        Ok(super::top_k(&scores, k.max(1)).into_iter().map(|i| set.candidates[i].position).collect())
    }
}

fn backbone_error(e: impl std::fmt::Display) -> PolicyError {
    PolicyError::Io(format!("backbone: {e}"))
}

/// What a reference matcher compares the current frame with.
enum Reference {
    Candidates {
        count: usize,
        embeddings: CandidateEmbeddings,
    },
    /// Normalised gallery embeddings and their positions.
    Gallery {
        rows: SearchRows,
        positions: Vec<MapPoint>,
    },
}

struct Shared {
    name: String,
    backbone: Frozen,
    reference: Reference,
}

/// The built-in `matcher` and `retrieval` models.
pub struct ReferenceMatcherFactory {
    shared: Arc<Shared>,
}

impl ReferenceMatcherFactory {
    /// `matcher`: frames matched against the step's `count` candidates.
    pub fn candidates(backbone: Frozen, count: usize) -> ReferenceMatcherFactory {
        let reference = Reference::Candidates { count, embeddings: CandidateEmbeddings::default() };
        ReferenceMatcherFactory { shared: Arc::new(Shared { name: "matcher".into(), backbone, reference }) }
    }

    /// `retrieval`: frames matched against a gallery of backbone features (one row of
    /// `backbone.width()` values per position).
    ///
    /// # Errors
    /// Rows and positions that do not pair up, or an empty gallery.
    pub fn gallery(
        backbone: Frozen,
        features: &[f32],
        positions: Vec<MapPoint>,
    ) -> Result<ReferenceMatcherFactory, String> {
        let width = backbone.width();
        if positions.is_empty() || features.len() != width * positions.len() {
            return Err(format!(
                "a gallery of {} positions needs {} feature values, got {}",
                positions.len(),
                width * positions.len(),
                features.len()
            ));
        }
        let reference = Reference::Gallery { rows: SearchRows::new(features, width)?, positions };
        Ok(ReferenceMatcherFactory { shared: Arc::new(Shared { name: "retrieval".into(), backbone, reference }) })
    }
}

impl PolicyFactory for ReferenceMatcherFactory {
    fn name(&self) -> String {
        self.shared.name.clone()
    }
    fn needs(&self) -> Needs {
        match &self.shared.reference {
            Reference::Candidates { count, .. } => Needs { candidates: Some(*count), ..Needs::default() },
            Reference::Gallery { .. } => Needs::default(),
        }
    }
    fn create(&self) -> Result<Box<dyn Policy>, PolicyError> {
        Ok(Box::new(ReferenceMatcher { shared: self.shared.clone() }))
    }
}

struct ReferenceMatcher {
    shared: Arc<Shared>,
}

impl Policy for ReferenceMatcher {
    fn reset(&mut self, _briefing: &Briefing) -> Result<(), PolicyError> {
        Ok(())
    }

    fn step(&mut self, observation: &Observation) -> Result<Answer, PolicyError> {
        Ok(self.step_ranked(observation, 1)?.answer)
    }

    fn step_ranked(&mut self, observation: &Observation, k: usize) -> Result<Ranked, PolicyError> {
        let current = observation.current().ok_or_else(|| PolicyError::Io("no frame".into()))?;
        let backbone = &self.shared.backbone;
        let query = normalised(backbone.features(&current.image).map_err(backbone_error)?);
        let positions = match &self.shared.reference {
            Reference::Candidates { embeddings, .. } => {
                let set = observation.candidates.ok_or_else(|| PolicyError::Io("no candidate set".into()))?;
                embeddings.ranked(set, &query, k, |image| backbone.features(image).map_err(backbone_error))?
            }
            Reference::Gallery { rows, positions } => {
                let ranked = rows.ranked(&query, k.max(1));
                if ranked.is_empty() {
                    return Err(PolicyError::Io("empty gallery".into()));
                }
                ranked.into_iter().map(|i| positions[i]).collect()
            }
        };
        Ok(Ranked { answer: Answer::Position { position: positions[0] }, positions })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_most_similar_row_wins_and_ties_go_to_the_first() {
        let rows = [1.0, 0.0, 0.0, 1.0, 0.6, 0.8, 0.0, 1.0];
        assert_eq!(most_similar(&[0.0, 1.0], &rows), Some(1));
        assert_eq!(most_similar(&[0.6, 0.8], &rows), Some(2));
        assert_eq!(most_similar(&[1.0, 0.0], &rows), Some(0));
        assert_eq!(most_similar(&[], &rows), None);
        assert_eq!(normalised(vec![3.0, 4.0]), vec![0.6, 0.8]);
        assert_eq!(normalised(vec![0.0, 0.0]), vec![0.0, 0.0]);
    }

    #[test]
    fn the_eight_lane_search_gives_the_answer_of_the_row_by_row_one() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let width = 37;
        for count in [1, 7, 8, 9, 16, 203] {
            let mut rows: Vec<f32> = (0..count * width).map(|_| rng.random_range(-1.0..1.0)).collect();
            // Ties: a later copy of a row, and a row all of zeros.
            if count > 2 {
                let first = rows[..width].to_vec();
                rows[(count - 1) * width..].copy_from_slice(&first);
                rows[width..2 * width].fill(0.0);
            }
            let normalised_rows: Vec<f32> = rows.chunks_exact(width).flat_map(|row| normalised(row.to_vec())).collect();
            let search = SearchRows::new(&rows, width).unwrap();
            assert_eq!(search.len(), count);
            for q in 0..50 {
                let query = if q < count {
                    normalised_rows[q * width..][..width].to_vec()
                } else {
                    normalised((0..width).map(|_| rng.random_range(-1.0..1.0)).collect())
                };
                assert_eq!(
                    search.most_similar(&query),
                    most_similar(&query, &normalised_rows),
                    "{count} rows, query {q}"
                );
            }
            let query = normalised((0..width).map(|_| rng.random_range(-1.0..1.0)).collect());
            let ranked = search.ranked(&query, 5);
            assert_eq!(ranked.len(), count.min(5));
            assert_eq!(ranked.first().copied(), search.most_similar(&query), "{count} rows: the best comes first");
            let score = |i: usize| -> f32 {
                normalised_rows[i * width..][..width].iter().zip(&query).map(|(a, b)| a * b).sum()
            };
            assert!(ranked.windows(2).all(|w| score(w[0]) >= score(w[1])), "{count} rows: best first");
            let outside = (0..count).filter(|i| !ranked.contains(i)).map(score).fold(f32::NEG_INFINITY, f32::max);
            assert!(ranked.last().is_none_or(|&i| score(i) >= outside), "{count} rows: none better left out");
            assert_eq!(search.most_similar(&vec![0.0; width]), Some(0), "all scores zero: the first row");
            assert_eq!(search.most_similar(&[1.0]), None, "a query of another width");
        }
        assert!(SearchRows::new(&[1.0; 10], 3).is_err());
        assert!(SearchRows::new(&[], 0).is_err());
    }
}
