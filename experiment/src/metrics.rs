//! Error against the reference and the spread of samples: what the tables and charts are made of.

use std::path::Path;

pub use gridlight_frames::rmse;
use gridlight_frames::squared_error;

use super::ExperimentError;
use gridlight_master::keys::Reconstruction;
use gridlight_master::recon::each_frame;
use gridlight_master::store::{FrameSnapshot, IngestHandle};

/// RMSE of the whole animation as the store holds it now, reconstructed as the outputs would be, and
/// the mean spp it holds; `None` while no pixel has a sample.
pub fn store_rmse(
    ingest: &IngestHandle,
    reference: &[Vec<[f32; 3]>],
    how: Reconstruction,
) -> Option<(f64, f64)> {
    let mut total = 0.0;
    let mut n = 0usize;
    let mut any = false;
    let (mut samples, mut pixels) = (0u64, 0u64);
    each_frame(
        reference.len() as u32,
        how,
        |f| ingest.snapshot(f),
        |f, cur, rec| {
            any |= cur.spp.iter().any(|&s| s > 0);
            samples += cur.spp.iter().map(|&s| s as u64).sum::<u64>();
            pixels += cur.spp.len() as u64;
            total += squared_error(&rec.rgb, &reference[f as usize]);
            n += rec.rgb.len() * 3;
            Ok(())
        },
    )
    .ok()?;
    any.then(|| {
        (
            (total / n.max(1) as f64).sqrt(),
            samples as f64 / pixels.max(1) as f64,
        )
    })
}

/// A finished run's frames as written (reconstructed colour and sample counts).
#[derive(Clone, Debug, Default)]
pub struct OutputFrames {
    pub rgb: Vec<Vec<[f32; 3]>>,
    pub spp: Vec<Vec<u32>>,
}

pub fn read_outputs(
    dir: &Path,
    frames: std::ops::Range<u32>,
) -> Result<OutputFrames, ExperimentError> {
    let mut o = OutputFrames::default();
    for f in frames {
        let frame = gridlight_frames::read_frame(&gridlight_frames::frame_path(dir, f, "exr"))
            .map_err(|e| ExperimentError::Invalid(e.to_string()))?;
        o.rgb.push(frame.rgb);
        o.spp.push(frame.spp.iter().map(|&s| s as u32).collect());
    }
    Ok(o)
}

/// The outputs' frames reconstructed again with `how`: a sampled pixel's output is its mean, so the
/// sampled pixels and their counts are all a reconstruction needs. The other pixels hold the first
/// reconstruction's fill: they are cleared first, as the store holds them, so none of it leaks into
/// this one (a frame without any sample stays black, as it would from the store).
pub fn reconstruct_outputs(
    o: &OutputFrames,
    (width, height): (u32, u32),
    how: Reconstruction,
) -> Vec<Vec<[f32; 3]>> {
    let mut out = Vec::with_capacity(o.rgb.len());
    let _ = each_frame(
        o.rgb.len() as u32,
        how,
        |f| {
            Ok::<_, std::convert::Infallible>(FrameSnapshot {
                width,
                height,
                mean: o.rgb[f as usize]
                    .iter()
                    .zip(&o.spp[f as usize])
                    .map(|(&c, &n)| if n > 0 { c } else { [0.0; 3] })
                    .collect(),
                spp: o.spp[f as usize].clone(),
                error: Vec::new(),
            })
        },
        |_, _, rec| {
            out.push(rec.rgb.clone());
            Ok(())
        },
    );
    out
}

/// Relative MSE: the mean over pixels and R, G, B of (a − b)² / (b² + 0.01), b the reference — the
/// error over brightness that adaptive samplers usually aim at (the 0.01 keeps black pixels finite).
pub fn relative_mse(a: &[[f32; 3]], b: &[[f32; 3]]) -> f64 {
    let mut total = 0.0;
    for (x, r) in a.iter().zip(b) {
        for c in 0..3 {
            let (x, r) = (x[c] as f64, r[c] as f64);
            total += (x - r).powi(2) / (r * r + 0.01);
        }
    }
    total / (3 * a.len().max(1)) as f64
}

/// Per frame, how many pixels have each spp (index = spp, up to the run's maximum).
pub fn spp_histograms(spp: &[Vec<u32>]) -> Vec<Vec<u64>> {
    let max = spp.iter().flatten().copied().max().unwrap_or(0) as usize;
    spp.iter()
        .map(|f| {
            let mut h = vec![0u64; max + 1];
            for &s in f {
                h[s as usize] += 1;
            }
            h
        })
        .collect()
}

/// Mean and standard deviation.
pub fn mean_std(v: &[f64]) -> (f64, f64) {
    let n = v.len().max(1) as f64;
    let m = v.iter().sum::<f64>() / n;
    let var = v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n;
    (m, var.sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relative_mse_weighs_error_by_brightness() {
        // The same absolute error of 0.1 costs 50× more on a pixel of 0.1 than on one of 1 (+0.01 each;
        // the inputs are f32, hence the tolerance).
        let dark = relative_mse(&[[0.2; 3]], &[[0.1; 3]]);
        let bright = relative_mse(&[[1.1; 3]], &[[1.0; 3]]);
        assert!((dark - 0.01 / 0.02).abs() < 1e-6, "{dark}");
        assert!((bright - 0.01 / 1.01).abs() < 1e-6, "{bright}");
        assert_eq!(relative_mse(&[[0.5; 3]], &[[0.5; 3]]), 0.0);
    }

    /// The outputs' sampled pixels reconstructed again give what the master's reconstruction gives
    /// on the store's frames (with their neighbours): sampled pixels kept, holes filled — by the
    /// nearest pixel of the frame, or first by the same pixel of a neighbouring frame — and nothing of
    /// the first reconstruction's fill, which the outputs hold in the holes, shows through (not even
    /// in a frame without a sample, which nearest cannot fill).
    #[test]
    fn outputs_reconstruct_again_as_the_store_would() {
        let (w, h) = (4u32, 3u32);
        let spp = vec![
            vec![1, 0, 2, 2, 0, 0, 1, 1, 1, 0, 0, 3],
            vec![0, 0, 0, 5, 1, 0, 0, 0, 2, 0, 0, 0],
            vec![2, 2, 0, 0, 0, 1, 1, 0, 0, 0, 4, 1],
            vec![0; 12],
        ];
        let value = |f: usize, i: usize, n: u32| [f as f32, i as f32, n as f32];
        // As the store holds them: means where sampled, zero elsewhere.
        let store: Vec<Vec<[f32; 3]>> = spp
            .iter()
            .enumerate()
            .map(|(f, s)| {
                s.iter()
                    .enumerate()
                    .map(|(i, &n)| if n > 0 { value(f, i, n) } else { [0.0; 3] })
                    .collect()
            })
            .collect();
        // As the outputs hold them: the holes filled by a first reconstruction.
        let fill = [7.0f32, 8.0, 9.0];
        let o = OutputFrames {
            rgb: store
                .iter()
                .zip(&spp)
                .map(|(f, s)| {
                    f.iter()
                        .zip(s)
                        .map(|(&c, &n)| if n > 0 { c } else { fill })
                        .collect()
                })
                .collect(),
            spp: spp.clone(),
        };
        let snap = |f: usize| FrameSnapshot {
            width: w,
            height: h,
            mean: store[f].clone(),
            spp: spp[f].clone(),
            error: Vec::new(),
        };
        for how in [Reconstruction::Nearest, Reconstruction::SpatioTemporal] {
            let got = reconstruct_outputs(&o, (w, h), how);
            assert_eq!(got.len(), 4);
            for f in 0..4 {
                let prev = (f > 0).then(|| snap(f - 1));
                let next = (f < 3).then(|| snap(f + 1));
                let want = gridlight_master::recon::reconstruct(
                    &snap(f),
                    prev.as_ref(),
                    next.as_ref(),
                    how,
                );
                assert_eq!(got[f], want.rgb, "{how:?} frame {f}");
                for i in 0..12 {
                    assert_ne!(got[f][i], fill, "{how:?} frame {f} pixel {i}: the old fill");
                    if spp[f][i] > 0 {
                        assert_eq!(got[f][i], store[f][i]);
                    }
                }
            }
        }
        // Frame 1 pixel 0 has no sample: the spatio-temporal rule takes the same pixel of the frames
        // before and after (both sampled: their mean), nearest a neighbour within frame 1.
        let st = reconstruct_outputs(&o, (w, h), Reconstruction::SpatioTemporal)[1][0];
        assert_eq!(st, [1.0, 0.0, 1.5]);
        assert_ne!(
            reconstruct_outputs(&o, (w, h), Reconstruction::Nearest)[1][0],
            st
        );
        // Frame 3 has no sample at all: nearest has nothing to take, the spatio-temporal rule
        // borrows frame 2's sampled pixels.
        assert_eq!(
            reconstruct_outputs(&o, (w, h), Reconstruction::Nearest)[3][0],
            [0.0; 3]
        );
        assert_eq!(
            reconstruct_outputs(&o, (w, h), Reconstruction::SpatioTemporal)[3][0],
            store[2][0]
        );
    }

    #[test]
    fn histograms_count_every_pixel_once() {
        let h = spp_histograms(&[vec![0, 2, 2, 5], vec![1, 1, 1, 1]]);
        assert_eq!(h[0], vec![1, 0, 2, 0, 0, 1]);
        assert_eq!(h[1], vec![0, 4, 0, 0, 0, 0]);
        assert!(h.iter().all(|f| f.iter().sum::<u64>() == 4));
    }
}
