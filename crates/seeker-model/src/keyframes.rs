//! Keyframes for visualisation: peaks of the cosine distance between consecutive
//! context vectors `C̃_t`, `C̃_{t+1}` (paper App. A).

/// `score[t] = 1 − cos(C̃_{t−1}, C̃_t)` for `t ≥ 1`, `score[0] = 0`. contexts: `T × [D]`.
pub fn scores(contexts: &[Vec<f32>]) -> Vec<f32> {
    let mut out = vec![0.0f32; contexts.len()];
    for t in 1..contexts.len() {
        let (a, b) = (&contexts[t - 1], &contexts[t]);
        let dot: f64 = a
            .iter()
            .zip(b)
            .map(|(x, y)| (*x as f64) * (*y as f64))
            .sum();
        let na: f64 = a.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
        let nb: f64 = b.iter().map(|x| (*x as f64).powi(2)).sum::<f64>().sqrt();
        out[t] = if na > 0.0 && nb > 0.0 {
            (1.0 - dot / (na * nb)) as f32
        } else {
            0.0
        };
    }
    out
}

/// Local maxima of `scores` at least `min_score` high and `min_gap` frames apart
/// (the higher peak wins).
pub fn peaks(scores: &[f32], min_score: f32, min_gap: usize) -> Vec<usize> {
    let mut candidates: Vec<usize> = (1..scores.len())
        .filter(|&t| {
            scores[t] >= min_score
                && scores[t] >= scores[t - 1]
                && (t + 1 >= scores.len() || scores[t] >= scores[t + 1])
        })
        .collect();
    candidates.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]).then(a.cmp(&b)));
    let mut kept: Vec<usize> = Vec::new();
    for t in candidates {
        if kept.iter().all(|&k| k.abs_diff(t) >= min_gap) {
            kept.push(t);
        }
    }
    kept.sort_unstable();
    kept
}

/// How two sets of frames agree within ±`tolerance` frames.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct Match {
    pub found: usize,
    pub reference: usize,
    /// Found frames with a reference frame within the tolerance (precision's numerator).
    pub found_near: usize,
    /// Reference frames with a found frame within the tolerance (recall's numerator).
    pub reference_near: usize,
}

impl Match {
    pub fn add(&mut self, o: Match) {
        self.found += o.found;
        self.reference += o.reference;
        self.found_near += o.found_near;
        self.reference_near += o.reference_near;
    }

    pub fn precision(&self) -> f64 {
        self.found_near as f64 / self.found.max(1) as f64
    }

    pub fn recall(&self) -> f64 {
        self.reference_near as f64 / self.reference.max(1) as f64
    }
}

/// Precision and recall of `found` against `reference` within ±`tolerance` frames.
pub fn match_within(found: &[usize], reference: &[usize], tolerance: usize) -> Match {
    let near = |t: usize, set: &[usize]| set.iter().any(|&r| r.abs_diff(t) <= tolerance);
    Match {
        found: found.len(),
        reference: reference.len(),
        found_near: found.iter().filter(|&&t| near(t, reference)).count(),
        reference_near: reference.iter().filter(|&&t| near(t, found)).count(),
    }
}

/// The `k` highest peaks of `scores` at least `min_gap` apart, in frame order.
pub fn top_peaks(scores: &[f32], k: usize, min_gap: usize) -> Vec<usize> {
    let mut all = peaks(scores, f32::MIN, min_gap);
    all.sort_by(|&a, &b| scores[b].total_cmp(&scores[a]).then(a.cmp(&b)));
    all.truncate(k);
    all.sort_unstable();
    all
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matching_within_a_tolerance() {
        let m = match_within(&[5, 20, 40], &[3, 22, 30], 3);
        assert_eq!(
            (m.found, m.reference, m.found_near, m.reference_near),
            (3, 3, 2, 2)
        );
        assert!((m.precision() - 2.0 / 3.0).abs() < 1e-12);
        // Two found frames near one reference: both count for precision, it once for recall.
        let m = match_within(&[10, 12], &[11], 1);
        assert_eq!((m.found_near, m.reference_near), (2, 1));
        assert_eq!(match_within(&[], &[4], 3).recall(), 0.0);
        let s = [0.0, 0.9, 0.1, 0.5, 0.0, 0.7, 0.0];
        assert_eq!(top_peaks(&s, 2, 1), vec![1, 5]);
        assert_eq!(top_peaks(&s, 5, 1), vec![1, 3, 5]);
    }

    #[test]
    fn identical_contexts_score_zero_and_a_switch_peaks() {
        let a = vec![1.0, 0.0];
        let b = vec![0.0, 1.0];
        let s = scores(&[a.clone(), a.clone(), b.clone(), b.clone(), a.clone()]);
        assert_eq!(s[0], 0.0);
        assert!(s[1].abs() < 1e-7);
        assert!((s[2] - 1.0).abs() < 1e-6);
        assert_eq!(peaks(&s, 0.5, 2), vec![2, 4]);
        assert_eq!(peaks(&s, 0.5, 3), vec![2]);
        let opposite = scores(&[vec![1.0, 1.0], vec![-1.0, -1.0]]);
        assert!((opposite[1] - 2.0).abs() < 1e-6);
    }
}
