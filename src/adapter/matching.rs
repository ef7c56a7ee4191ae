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

use super::{Answer, Briefing, CandidateSet, Needs, Observation, Policy, PolicyError, PolicyFactory};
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
        let rows = self.get_or_embed(set, embed)?;
        let index = most_similar(query, &rows).ok_or_else(|| PolicyError::Io("empty candidate set".into()))?;
        Ok(set.candidates[index].position)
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
    /// Normalised gallery embeddings (rows) and their positions.
    Gallery {
        rows: Vec<f32>,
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
        let rows: Vec<f32> = features.chunks_exact(width).flat_map(|row| normalised(row.to_vec())).collect();
        let reference = Reference::Gallery { rows, positions };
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
        let current = observation.current().ok_or_else(|| PolicyError::Io("no frame".into()))?;
        let backbone = &self.shared.backbone;
        let query = normalised(backbone.features(&current.image).map_err(backbone_error)?);
        let position = match &self.shared.reference {
            Reference::Candidates { embeddings, .. } => {
                let set = observation.candidates.ok_or_else(|| PolicyError::Io("no candidate set".into()))?;
                embeddings.nearest(set, &query, |image| backbone.features(image).map_err(backbone_error))?
            }
            Reference::Gallery { rows, positions } => {
                let index = most_similar(&query, rows).ok_or_else(|| PolicyError::Io("empty gallery".into()))?;
                positions[index]
            }
        };
        Ok(Answer::Position { position })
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
}
