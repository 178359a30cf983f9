//! `gridlight-master check DIR`: whether a finished run's outputs hold what its summary says — every
//! frame there with its channels, radiance finite and non-negative, the spp of every pixel summing to
//! `samples_accepted`, no pixel above the passes handed out. Read from the EXRs, not from the store:
//! what a user (or a cluster script) would hand on.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

#[derive(Args)]
pub struct CheckArgs {
    /// A run's output folder (frame_NNNN.exr and summary.json).
    pub dir: PathBuf,
}

/// Prints one JSON line with the figures and `ok`; an error exit when a check fails.
pub fn check(a: CheckArgs) -> Result<()> {
    let s = gridlight_frames::read_summary(&a.dir)
        .with_context(|| format!("{} holds no finished run", a.dir.display()))?;
    let cap = s.passes * s.spp_per_pass as u64;
    let pixels = s.width as usize * s.height as usize;
    let mut problems = Vec::new();
    let (mut spp_sum, mut max_spp) = (0u64, 0u64);
    for f in s.first_frame..s.first_frame + s.frames {
        let path = gridlight_frames::frame_path(&a.dir, f, "exr");
        let frame = match gridlight_frames::read_frame(&path) {
            Ok(fr) => fr,
            Err(e) => {
                problems.push(format!("frame {f}: {e}"));
                continue;
            }
        };
        if frame.rgb.len() != pixels || frame.spp.len() != pixels {
            problems.push(format!(
                "frame {f}: {} pixels, the run is {}x{}",
                frame.rgb.len(),
                s.width,
                s.height
            ));
            continue;
        }
        if frame
            .rgb
            .iter()
            .flatten()
            .any(|c| !c.is_finite() || *c < 0.0)
        {
            problems.push(format!("frame {f}: a non-finite or negative radiance"));
        }
        for &spp in &frame.spp {
            spp_sum += spp as u64;
            max_spp = max_spp.max(spp as u64);
        }
        if !gridlight_frames::frame_path(&a.dir, f, "png").exists() {
            problems.push(format!("frame {f}: no PNG"));
        }
    }
    let accepted = s.accounting.samples_accepted;
    if spp_sum != accepted {
        problems.push(format!(
            "the frames' spp sum to {spp_sum}, the summary accepted {accepted} samples"
        ));
    }
    if max_spp > cap {
        problems.push(format!(
            "a pixel has {max_spp} spp after {} passes of {} spp",
            s.passes, s.spp_per_pass
        ));
    }
    let ok = problems.is_empty();
    println!(
        "{}",
        serde_json::json!({
            "frames": s.frames,
            "spp_sum": spp_sum,
            "samples_accepted": accepted,
            "samples_lost": s.accounting.samples_lost,
            "max_spp": max_spp,
            "passes": s.passes,
            "spp_per_pass": s.spp_per_pass,
            "overshoot_s": s.overshoot_s,
            "workers_seen": s.workers_seen,
            "ok": ok,
            "problems": problems,
        })
    );
    anyhow::ensure!(ok, "{}: {}", a.dir.display(), problems.join("; "));
    Ok(())
}
