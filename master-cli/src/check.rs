//! `gridlight-master check DIR`: whether a finished run's outputs hold what its summary says — every
//! frame there with its channels, radiance finite and non-negative, every spp a whole number, each
//! frame's spp summing to its `frame_mean_spp` × pixels and all of them to `samples_accepted`, no
//! pixel above the passes handed out. Read from the EXRs, not from the store: what a user (or a
//! cluster script) would hand on. Each problem names its frame (and pixel, where there is one).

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
        if !path.exists() {
            problems.push(format!("frame {f}: {} is missing", path.display()));
            continue;
        }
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
        let at = |i: usize| (i % s.width as usize, i / s.width as usize);
        let bad_radiance = frame.rgb.iter().enumerate().find_map(|(i, p)| {
            (0..3)
                .find(|&c| !p[c].is_finite() || p[c] < 0.0)
                .map(|c| (i, ["R", "G", "B"][c], p[c]))
        });
        if let Some((i, ch, v)) = bad_radiance {
            let n = frame
                .rgb
                .iter()
                .filter(|p| p.iter().any(|c| !c.is_finite() || *c < 0.0))
                .count();
            problems.push(format!(
                "frame {f}: pixel {:?} has {ch} = {v} ({n} pixels with a NaN, infinite or negative radiance)",
                at(i)
            ));
        }
        if let Some((i, &v)) = frame
            .spp
            .iter()
            .enumerate()
            .find(|&(_, &v)| !(v.is_finite() && v >= 0.0 && v.fract() == 0.0))
        {
            problems.push(format!(
                "frame {f}: pixel {:?} has spp = {v}, not a whole number of samples",
                at(i)
            ));
        }
        let mut frame_sum = 0u64;
        for &spp in &frame.spp {
            frame_sum += spp as u64;
            max_spp = max_spp.max(spp as u64);
        }
        spp_sum += frame_sum;
        // The summary's per-frame means are the store's sums over the frame's pixels.
        let k = (f - s.first_frame) as usize;
        if s.frame_mean_spp.len() == s.frames as usize {
            let expected = (s.frame_mean_spp[k] * pixels as f64).round() as u64;
            if frame_sum != expected {
                problems.push(format!(
                    "frame {f}: its pixels' spp sum to {frame_sum}, the summary's frame_mean_spp says {expected}"
                ));
            }
        }
        if !gridlight_frames::frame_path(&a.dir, f, "png").exists() {
            problems.push(format!("frame {f}: no PNG"));
        }
    }
    if let Err(p) = gridlight_frames::check_spp_sum(spp_sum, &s) {
        problems.push(p);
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
            "samples_accepted": s.accounting.samples_accepted,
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
