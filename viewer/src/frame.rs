//! Frames as the viewer displays them: decoded from the monitor's `FrameImage` (RGBA8 or RGB f16),
//! asked for at display size, and compared with a reference (|error| view, per-frame RMSE).

use gridlight_proto::v1;

use crate::view::{Tonemap, tonemap};

/// Linear radiance (when the master sent f16) or display colours (RGBA8), with the spp per pixel.
#[derive(Clone, Debug, PartialEq)]
pub enum Pixels {
    Linear(Vec<[f32; 3]>),
    Display(Vec<[u8; 4]>),
}

#[derive(Clone, Debug, PartialEq)]
pub struct Decoded {
    pub frame: u32,
    pub width: u32,
    pub height: u32,
    pub pixels: Pixels,
    pub spp: Vec<f32>,
    /// The master's estimated standard error per pixel (0: not known); empty from a master without it.
    pub estimate: Vec<f32>,
}

impl Decoded {
    /// RGBA8 for the screen: linear pixels are tonemapped here (so EV and the curve change without a
    /// new request); RGBA8 frames were tonemapped by the master and are shown as they are.
    pub fn rgba(&self, ev: f32, op: Tonemap) -> Vec<[u8; 4]> {
        match &self.pixels {
            Pixels::Linear(v) => v
                .iter()
                .map(|&c| {
                    let [r, g, b] = tonemap(c, ev, op);
                    [r, g, b, 255]
                })
                .collect(),
            Pixels::Display(v) => v.clone(),
        }
    }
}

/// Checks and decodes a frame from the monitor; a malformed one is an error, never a panic.
pub fn decode(f: &v1::FrameImage) -> Result<Decoded, String> {
    let n = f.width as usize * f.height as usize;
    if n == 0 {
        return Err(format!("frame {}: empty image", f.frame));
    }
    if f.spp.len() != n {
        return Err(format!(
            "frame {}: {} spp values for {n} pixels",
            f.frame,
            f.spp.len()
        ));
    }
    let pixels = match v1::FrameFormat::try_from(f.format) {
        Ok(v1::FrameFormat::Rgba8) => {
            if f.data.len() != n * 4 {
                return Err(format!(
                    "frame {}: {} bytes of RGBA8 for {n} pixels",
                    f.frame,
                    f.data.len()
                ));
            }
            Pixels::Display(
                f.data
                    .chunks_exact(4)
                    .map(|c| [c[0], c[1], c[2], c[3]])
                    .collect(),
            )
        }
        Ok(v1::FrameFormat::RgbF16) => {
            if f.data.len() != n * 6 {
                return Err(format!(
                    "frame {}: {} bytes of RGB f16 for {n} pixels",
                    f.frame,
                    f.data.len()
                ));
            }
            let h = |c: &[u8]| half::f16::from_le_bytes([c[0], c[1]]).to_f32();
            Pixels::Linear(
                f.data
                    .chunks_exact(6)
                    .map(|c| [h(&c[0..2]), h(&c[2..4]), h(&c[4..6])])
                    .collect(),
            )
        }
        _ => return Err(format!("frame {}: unknown format {}", f.frame, f.format)),
    };
    Ok(Decoded {
        frame: f.frame,
        width: f.width,
        height: f.height,
        pixels,
        spp: f.spp.clone(),
        estimate: if f.error.len() == n {
            f.error.clone()
        } else {
            Vec::new()
        },
    })
}

/// The size to ask for so a `run`-sized frame fills `view` pixels: the aspect kept, never above the
/// run's size (the master only filters down), at least 1×1.
pub fn request_size(run: (u32, u32), view: (f32, f32)) -> (u32, u32) {
    let (w, h) = (run.0.max(1) as f32, run.1.max(1) as f32);
    let side = |v: f32, run: f32| {
        if v.is_finite() {
            v / run
        } else {
            f32::INFINITY
        }
    };
    let s = side(view.0, w).min(side(view.1, h)).clamp(0.0, 1.0);
    (
        ((w * s).round() as u32).clamp(1, run.0.max(1)),
        ((h * s).round() as u32).clamp(1, run.1.max(1)),
    )
}

/// Per-pixel |a − b| averaged over the channels (the error view), or `None` when the sizes differ.
pub fn abs_error(a: &[[f32; 3]], b: &[[f32; 3]]) -> Option<Vec<f32>> {
    (a.len() == b.len()).then(|| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (0..3).map(|c| (x[c] - y[c]).abs()).sum::<f32>() / 3.0)
            .collect()
    })
}

/// RMSE over the pixels and channels (as the experiments compute it), or `None` when sizes differ.
pub fn rmse(a: &[[f32; 3]], b: &[[f32; 3]]) -> Option<f64> {
    (a.len() == b.len() && !a.is_empty()).then(|| gridlight_frames::rmse(a, b))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn f16s(v: &[f32]) -> Vec<u8> {
        v.iter()
            .flat_map(|&x| half::f16::from_f32(x).to_le_bytes())
            .collect()
    }

    #[test]
    fn frames_decode_in_both_formats() {
        let f = v1::FrameImage {
            frame: 3,
            width: 2,
            height: 1,
            format: v1::FrameFormat::RgbF16 as i32,
            data: f16s(&[0.5, 1.0, 2.0, 0.0, 0.25, 0.125]).into(),
            spp: vec![4.0, 5.0],
            error: vec![0.1, 0.0],
        };
        let d = decode(&f).unwrap();
        assert_eq!(d.estimate, vec![0.1, 0.0]);
        // A master without estimates, or a list of the wrong length: no estimate, the frame still shows.
        for error in [vec![], vec![0.5]] {
            let old = v1::FrameImage { error, ..f.clone() };
            assert!(decode(&old).unwrap().estimate.is_empty());
        }
        assert_eq!(
            d.pixels,
            Pixels::Linear(vec![[0.5, 1.0, 2.0], [0.0, 0.25, 0.125]])
        );
        // Tonemapped at display time: one stop down halves the radiance.
        assert_eq!(
            d.rgba(-1.0, Tonemap::Clamp)[0],
            [
                tonemap([0.25, 0.5, 1.0], 0.0, Tonemap::Clamp)[0],
                tonemap([0.25, 0.5, 1.0], 0.0, Tonemap::Clamp)[1],
                tonemap([0.25, 0.5, 1.0], 0.0, Tonemap::Clamp)[2],
                255
            ]
        );
        let g = v1::FrameImage {
            format: v1::FrameFormat::Rgba8 as i32,
            data: vec![1, 2, 3, 255, 4, 5, 6, 255].into(),
            ..f.clone()
        };
        assert_eq!(
            decode(&g).unwrap().rgba(3.0, Tonemap::Aces)[1],
            [4, 5, 6, 255]
        );
    }

    #[test]
    fn malformed_frames_are_errors() {
        let good = v1::FrameImage {
            frame: 1,
            width: 2,
            height: 2,
            format: v1::FrameFormat::Rgba8 as i32,
            data: vec![0; 16].into(),
            spp: vec![0.0; 4],
            error: Vec::new(),
        };
        assert!(decode(&good).is_ok());
        for (bad, says) in [
            (
                v1::FrameImage {
                    data: vec![0; 15].into(),
                    ..good.clone()
                },
                "15 bytes",
            ),
            (
                v1::FrameImage {
                    spp: vec![0.0; 3],
                    ..good.clone()
                },
                "3 spp values",
            ),
            (
                v1::FrameImage {
                    format: 99,
                    ..good.clone()
                },
                "unknown format",
            ),
            (
                v1::FrameImage {
                    width: 0,
                    ..good.clone()
                },
                "empty",
            ),
        ] {
            let e = decode(&bad).unwrap_err();
            assert!(e.contains(says), "{e}");
        }
    }

    #[test]
    fn requests_fit_the_view_and_never_exceed_the_run() {
        assert_eq!(request_size((320, 240), (160.0, 500.0)), (160, 120));
        assert_eq!(request_size((320, 240), (4000.0, 4000.0)), (320, 240));
        assert_eq!(request_size((320, 240), (0.0, 0.0)), (1, 1));
        // An unknown view side does not constrain; only the known one does.
        assert_eq!(request_size((320, 240), (f32::NAN, 10.0)), (13, 10));
        assert_eq!(request_size((320, 240), (f32::NAN, f32::NAN)), (320, 240));
    }

    #[test]
    fn error_views_and_rmse_compare_like_sized_images() {
        let a = vec![[1.0f32, 1.0, 1.0]; 4];
        let mut b = a.clone();
        b[0] = [4.0, 1.0, 1.0];
        assert_eq!(abs_error(&a, &b).unwrap()[0], 1.0);
        assert!((rmse(&a, &b).unwrap() - (9.0f64 / 12.0).sqrt()).abs() < 1e-12);
        assert!(abs_error(&a, &b[..3]).is_none());
        assert!(rmse(&[], &[]).is_none());
    }
}
