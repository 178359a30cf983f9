//! Frames for monitors: the current mean radiance of one frame, box-filtered to the requested size,
//! as tonemapped sRGB or linear half floats, with its spp map.

use gridlight_proto::v1::{FrameFormat, FrameImage};

use crate::store::FrameSnapshot;
use gridlight_frames::tonemap as srgb8;

/// `width`/`height` of 0 mean the frame's own; larger than the frame is clamped to it. Each output pixel
/// averages the radiance of the sampled pixels it covers (unsampled ones do not darken it) and reports
/// their mean spp.
pub fn frame_image(
    frame: u32,
    snap: &FrameSnapshot,
    width: u32,
    height: u32,
    format: FrameFormat,
    ev: f32,
) -> FrameImage {
    let (sw, sh) = (snap.width as usize, snap.height as usize);
    let w = if width == 0 {
        sw
    } else {
        (width as usize).min(sw)
    };
    let h = if height == 0 {
        sh
    } else {
        (height as usize).min(sh)
    };
    let mut rgb = vec![[0f32; 3]; w * h];
    let mut spp = vec![0f32; w * h];
    let mut error = vec![0f32; if snap.error.is_empty() { 0 } else { w * h }];
    for oy in 0..h {
        let (y0, y1) = (oy * sh / h, ((oy + 1) * sh / h).max(oy * sh / h + 1));
        for ox in 0..w {
            let (x0, x1) = (ox * sw / w, ((ox + 1) * sw / w).max(ox * sw / w + 1));
            let (mut acc, mut n, mut s) = ([0f32; 3], 0u32, 0u64);
            let (mut e2, mut ne) = (0f32, 0u32);
            for y in y0..y1 {
                for x in x0..x1 {
                    let i = y * sw + x;
                    s += snap.spp[i] as u64;
                    if let Some(&e) = snap.error.get(i).filter(|e| **e >= 0.0) {
                        e2 += e * e;
                        ne += 1;
                    }
                    if snap.spp[i] > 0 {
                        for (a, m) in acc.iter_mut().zip(snap.mean[i]) {
                            *a += m;
                        }
                        n += 1;
                    }
                }
            }
            let o = oy * w + ox;
            if n > 0 {
                rgb[o] = acc.map(|c| c / n as f32);
            }
            spp[o] = s as f32 / ((y1 - y0) * (x1 - x0)) as f32;
            if ne > 0 {
                error[o] = (e2 / ne as f32).sqrt();
            }
        }
    }
    let scale = ev.exp2();
    let data: Vec<u8> = match format {
        FrameFormat::Rgba8 => rgb
            .iter()
            .flat_map(|p| {
                [
                    srgb8(p[0] * scale),
                    srgb8(p[1] * scale),
                    srgb8(p[2] * scale),
                    255,
                ]
            })
            .collect(),
        FrameFormat::RgbF16 => rgb
            .iter()
            .flat_map(|p| p.iter().flat_map(|&c| half::f16::from_f32(c).to_le_bytes()))
            .collect(),
    };
    FrameImage {
        frame,
        width: w as u32,
        height: h as u32,
        format: format as i32,
        data: data.into(),
        spp,
        error,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn box_filter_ignores_unsampled_pixels() {
        let snap = FrameSnapshot {
            width: 4,
            height: 2,
            mean: vec![
                [1.0; 3], [3.0; 3], [0.0; 3], [2.0; 3], [1.0; 3], [1.0; 3], [0.0; 3], [0.0; 3],
            ],
            spp: vec![1, 1, 0, 4, 2, 2, 0, 0],
            error: vec![0.5, -1.0, -1.0, 0.1, 0.2, 0.2, -1.0, -1.0],
        };
        let img = frame_image(0, &snap, 2, 1, FrameFormat::RgbF16, 0.0);
        assert_eq!((img.width, img.height), (2, 1));
        let px: Vec<f32> = img
            .data
            .chunks(2)
            .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())
            .collect();
        // Left block: (1 + 3 + 1 + 1) / 4; right block: only the pixel with 4 spp counts.
        assert_eq!(px[0], 1.5);
        assert_eq!(px[3], 2.0);
        assert_eq!(img.spp, vec![1.5, 1.0]);
        // RMS of the known errors: left √((0.25 + 0.04 + 0.04)/3), right 0.1.
        assert!(
            (img.error[0] - (0.33f32 / 3.0).sqrt()).abs() < 1e-6,
            "{:?}",
            img.error
        );
        assert!((img.error[1] - 0.1).abs() < 1e-6, "{:?}", img.error);
        let full = frame_image(0, &snap, 0, 0, FrameFormat::Rgba8, 0.0);
        assert_eq!((full.width, full.height, full.data.len()), (4, 2, 32));
        assert_eq!(full.data[3], 255);
    }
}
