//! What the records say about each pixel's error: the per-sample variance of its luminance, for the
//! adaptive scheduler ([`crate::sched::Amqs`]) and the viewer's error view.
//!
//! A record keeps, besides the colour sum and count, `lum_sq` = Σ over its results of n_i·m_i², with
//! n_i a result's samples and m_i their mean luminance. Whatever the n_i, E[lum_sq − S²/N] = (k − 1)·σ²
//! (σ² the per-sample variance, S the luminance sum, N = Σ n_i, k the number of results), so
//! σ̂² = (lum_sq − S²/N)/(k − 1) is unbiased once k is known. The record does not hold k: it is N over
//! the samples each result carries, which a schedule that gives every visit the same count knows
//! (AMQS: `spp_per_pass`, always one pass deep). Under deep MQS jobs the estimate is biased low.

use super::*;
use crate::estimates::{Estimates, luminance};

impl Record {
    /// The per-sample variance of this pixel's luminance, from results of `per_result` samples each;
    /// `None` with fewer than two results (nothing to say yet).
    pub fn variance(&self, per_result: u32) -> Option<f32> {
        let n = self.count as f64;
        let k = (n / per_result.max(1) as f64).round();
        if k < 2.0 {
            return None;
        }
        let s = luminance(self.sum) as f64;
        Some(((self.lum_sq as f64 - s * s / n) / (k - 1.0)).max(0.0) as f32)
    }

    /// The estimated standard error of this pixel's mean luminance: √(σ̂²/N).
    pub fn std_error(&self, per_result: u32) -> Option<f32> {
        Some((self.variance(per_result)? / self.count as f32).sqrt())
    }
}

impl Store {
    /// The mean over pixels with an estimate of the squared standard error of their mean luminance
    /// (σ̂²/N), or `None` where no pixel has one yet: one pass over the records in file order, no
    /// per-pixel allocation (progress reports ask every few seconds).
    pub fn mean_error_sq(&self, per_result: u32) -> Option<f64> {
        self.assert_synced();
        let (mut sum, mut n) = (0.0, 0u64);
        let mut behind = ReleaseBehind::new(self);
        for (rank, r) in self.records().iter().enumerate() {
            behind.at(rank as u64);
            if let Some(v) = r.variance(per_result) {
                sum += v as f64 / r.count as f64;
                n += 1;
            }
        }
        if self.budget_bound() {
            self.release_pages();
        }
        (n > 0).then(|| sum / n as f64)
    }

    /// Every pixel's count and variance estimate, from results of `per_result` samples each. Reads
    /// every record once, in record order (released behind where the store is larger than its
    /// resident budget).
    pub fn estimates(&self, per_result: u32) -> Estimates {
        self.assert_synced();
        let k = &self.header.keys;
        let n = self.pixels as usize;
        let mut e = Estimates {
            count: vec![0; n],
            variance: vec![f32::NAN; n],
        };
        let recs = self.records();
        let mut put = |i: usize, r: &Record| {
            e.count[i] = r.count;
            e.variance[i] = r.variance(per_result).unwrap_or(f32::NAN);
        };
        match &self.layout {
            Layout::FrameMajor => {
                for (i, r) in recs.iter().enumerate() {
                    put(i, r);
                }
            }
            Layout::Walk(w) => {
                let mut behind = ReleaseBehind::new(self);
                w.for_each(|rank, v| {
                    behind.at(rank);
                    let i = ((v.frame as u64 * k.height as u64 + v.y as u64) * k.width as u64
                        + v.x as u64) as usize;
                    put(i, &recs[rank as usize]);
                });
                if self.budget_bound() {
                    self.release_pages();
                }
            }
        }
        e
    }
}
