//! Finishing a run: reconstruct every frame from the store and write the outputs and the summary.

use std::path::Path;

use crate::output::{self, OutputError, Summary};
use crate::recon::{Reconstruction, each_frame};
use crate::store::Store;

/// Facts about the run that the store does not hold.
#[derive(Clone, Debug)]
pub struct RunFacts {
    pub deadline_s: f64,
    pub elapsed_s: f64,
    pub passes: u64,
    /// The animation's frame rate (for players and the viewer's timeline).
    pub fps: f32,
}

/// Writes every frame (EXR + PNG) and `summary.json` into `dir`; returns the summary.
pub fn write_outputs(
    store: &Store,
    dir: &Path,
    how: Reconstruction,
    facts: &RunFacts,
) -> Result<Summary, OutputError> {
    std::fs::create_dir_all(dir).map_err(|e| OutputError::Write {
        path: dir.display().to_string(),
        message: e.to_string(),
    })?;
    let k = store.keys().clone();
    let st = store.state().clone();
    let mut s = Summary {
        method: k.method.label().into(),
        faults: k.faults.label(),
        deadline_s: facts.deadline_s,
        elapsed_s: facts.elapsed_s,
        frames: k.frames,
        first_frame: k.first_frame,
        width: k.width,
        height: k.height,
        samples_accepted: st.samples_accepted,
        samples_rejected: st.samples_rejected,
        samples_lost: st.samples_lost,
        passes: facts.passes,
        spp_per_pass: k.spp_per_pass,
        fps: facts.fps,
        min_spp: u32::MAX,
        max_spp: 0,
        ..Summary::default()
    };
    let mut total = 0u64;
    let mut frames = store.frames()?;
    each_frame(
        k.frames,
        how,
        |f| frames.take(f).map_err(OutputError::from),
        |f, cur, rec| {
            output::write_frame(dir, k.first_frame + f, cur, rec)?;
            let frame_total: u64 = cur.spp.iter().map(|&c| c as u64).sum();
            total += frame_total;
            s.min_spp = s.min_spp.min(*cur.spp.iter().min().unwrap());
            s.max_spp = s.max_spp.max(*cur.spp.iter().max().unwrap());
            s.reconstructed_pixels += rec.filled.iter().filter(|&&b| b).count() as u64;
            s.frame_mean_spp
                .push(frame_total as f64 / cur.spp.len() as f64);
            Ok(())
        },
    )?;
    s.mean_spp = total as f64 / store.pixels() as f64;
    output::write_summary(dir, &s)?;
    Ok(s)
}
