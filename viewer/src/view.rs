//! What the viewer shows, as plain functions of the data (no window): tonemapping with exposure, the
//! spp heatmap and its legend, the count-vs-spp histogram of a frame, and the timeline (scrubbing,
//! play/loop at the animation's fps, the density strip coloured by each frame's mean spp).

/// How linear radiance becomes a display value.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum Tonemap {
    /// Clip at 1.
    #[default]
    Clamp,
    /// Narkowicz's fit of the ACES filmic curve: highlights roll off instead of clipping.
    Aces,
}

fn linear_to_srgb(c: f32) -> f32 {
    let c = c.clamp(0.0, 1.0);
    if c <= 0.003_130_8 {
        c * 12.92
    } else {
        1.055 * c.powf(1.0 / 2.4) - 0.055
    }
}

/// One pixel to sRGB 8-bit after an exposure of `ev` stops. Non-finite input shows black.
pub fn tonemap(rgb: [f32; 3], ev: f32, op: Tonemap) -> [u8; 3] {
    let k = 2f32.powf(ev);
    rgb.map(|c| {
        let x = if c.is_finite() { (c * k).max(0.0) } else { 0.0 };
        let y = match op {
            Tonemap::Clamp => x,
            Tonemap::Aces => (x * (2.51 * x + 0.03)) / (x * (2.43 * x + 0.59) + 0.14),
        };
        (linear_to_srgb(y) * 255.0 + 0.5) as u8
    })
}

/// Viridis-like colour for `t` in [0, 1] (clamped): dark blue → green → yellow.
pub fn heat(t: f32) -> [u8; 3] {
    const STOPS: [[f32; 3]; 5] = [
        [68.0, 1.0, 84.0],
        [59.0, 82.0, 139.0],
        [33.0, 145.0, 140.0],
        [94.0, 201.0, 98.0],
        [253.0, 231.0, 37.0],
    ];
    let t = if t.is_finite() {
        t.clamp(0.0, 1.0)
    } else {
        0.0
    } * (STOPS.len() - 1) as f32;
    let i = (t.floor() as usize).min(STOPS.len() - 2);
    let f = t - i as f32;
    [0, 1, 2].map(|c| (STOPS[i][c] + (STOPS[i + 1][c] - STOPS[i][c]) * f).round() as u8)
}

/// The spp heatmap's scale: 0 spp is the darkest colour, `max` the brightest, linear between.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SppScale {
    pub max: f32,
}

impl SppScale {
    /// A scale that fits `spp` (at least 1, so an empty frame is not divided by zero).
    pub fn fit(spp: &[f32]) -> SppScale {
        SppScale {
            max: spp
                .iter()
                .copied()
                .filter(|s| s.is_finite())
                .fold(1.0, f32::max),
        }
    }

    pub fn colour(&self, spp: f32) -> [u8; 3] {
        heat(spp / self.max)
    }

    /// `n` evenly spaced legend entries from 0 to `max`: (spp, colour).
    pub fn legend(&self, n: usize) -> Vec<(f32, [u8; 3])> {
        let n = n.max(2);
        (0..n)
            .map(|i| {
                let s = self.max * i as f32 / (n - 1) as f32;
                (s, self.colour(s))
            })
            .collect()
    }
}

/// Pixels per spp value (index = spp, up to the frame's maximum): the paper's Fig 6 for one frame.
pub fn spp_histogram(spp: &[f32]) -> Vec<u64> {
    let max = spp
        .iter()
        .copied()
        .filter(|s| s.is_finite() && *s >= 0.0)
        .fold(0.0, f32::max) as usize;
    let mut h = vec![0u64; max + 1];
    for &s in spp.iter().filter(|s| s.is_finite() && **s >= 0.0) {
        h[s as usize] += 1;
    }
    h
}

/// The frame scrubber: which frame is shown and how playback moves it.
#[derive(Clone, Debug, PartialEq)]
pub struct Timeline {
    /// Absolute number of the first frame.
    pub first: u32,
    pub frames: u32,
    pub fps: f32,
    /// Index into the run's frames (0 ..frames).
    pub current: u32,
    pub playing: bool,
    pub looping: bool,
    /// Playback time not yet turned into whole frames (in frames).
    carry: f64,
}

impl Timeline {
    pub fn new(first: u32, frames: u32, fps: f32) -> Timeline {
        Timeline {
            first,
            frames: frames.max(1),
            fps: if fps.is_finite() && fps > 0.0 {
                fps
            } else {
                24.0
            },
            current: 0,
            playing: false,
            looping: true,
            carry: 0.0,
        }
    }

    /// The absolute frame number shown.
    pub fn frame(&self) -> u32 {
        self.first + self.current
    }

    /// Shows absolute frame `f` (clamped into the run).
    pub fn seek(&mut self, f: u32) {
        self.current = f.saturating_sub(self.first).min(self.frames - 1);
        self.carry = 0.0;
    }

    /// One frame forward (`+1`) or back (`-1`), as the arrow keys do: wraps when looping.
    pub fn step(&mut self, by: i64) {
        let n = self.frames as i64;
        let next = self.current as i64 + by;
        self.current = if self.looping {
            next.rem_euclid(n) as u32
        } else {
            next.clamp(0, n - 1) as u32
        };
    }

    /// Advances playback by `dt` seconds of wall time; returns whether the frame changed. Without
    /// looping, playback stops on the last frame.
    pub fn tick(&mut self, dt: f32) -> bool {
        if !self.playing || !dt.is_finite() || dt <= 0.0 {
            return false;
        }
        self.carry += dt as f64 * self.fps as f64;
        // (A hair of slack so 0.02 s + 0.48 s at 24 fps is the 12 frames it should be.)
        let whole = (self.carry + 1e-6).floor();
        if whole < 1.0 {
            return false;
        }
        self.carry = (self.carry - whole).max(0.0);
        let before = self.current;
        if !self.looping && self.current as f64 + whole >= (self.frames - 1) as f64 {
            self.current = self.frames - 1;
            self.playing = false;
        } else {
            self.step(whole as i64);
        }
        self.current != before
    }

    /// The density strip: one colour per frame from its mean spp, on a common scale.
    pub fn density_strip(frame_mean_spp: &[f64]) -> Vec<[u8; 3]> {
        let max = frame_mean_spp
            .iter()
            .copied()
            .filter(|s| s.is_finite())
            .fold(1e-9, f64::max);
        frame_mean_spp
            .iter()
            .map(|&s| heat((s / max) as f32))
            .collect()
    }
}

/// Fills the pixels where `empty` is set with the colour of the nearest filled pixel (city-block
/// distance, two raster sweeps), so a live frame early in the run shows its estimate of every pixel
/// rather than black holes. The outputs reconstruct across frames too; a live view has one frame only.
/// Leaves `rgb` as it is when nothing is filled.
pub fn fill_empty(width: usize, height: usize, rgb: &mut [[f32; 3]], empty: &[bool]) {
    assert_eq!(rgb.len(), width * height);
    assert_eq!(empty.len(), width * height);
    const FAR: u32 = u32::MAX / 2;
    if empty.iter().all(|&e| e) {
        return;
    }
    // dist and the source pixel each empty pixel copies from.
    let mut dist: Vec<u32> = empty.iter().map(|&e| if e { FAR } else { 0 }).collect();
    let mut from: Vec<usize> = (0..rgb.len()).collect();
    let mut relax = |i: usize, j: usize, dist: &mut Vec<u32>| {
        if dist[j] + 1 < dist[i] {
            dist[i] = dist[j] + 1;
            from[i] = from[j];
        }
    };
    for y in 0..height {
        for x in 0..width {
            let i = y * width + x;
            if x > 0 {
                relax(i, i - 1, &mut dist);
            }
            if y > 0 {
                relax(i, i - width, &mut dist);
            }
        }
    }
    for y in (0..height).rev() {
        for x in (0..width).rev() {
            let i = y * width + x;
            if x + 1 < width {
                relax(i, i + 1, &mut dist);
            }
            if y + 1 < height {
                relax(i, i + width, &mut dist);
            }
        }
    }
    for i in 0..rgb.len() {
        if empty[i] {
            rgb[i] = rgb[from[i]];
        }
    }
}

/// `rgb` (`w`×`h`) box-filtered down to `nw`×`nh` with the same integer pixel ranges the master's
/// monitor uses, so a reference compares pixel for pixel with a frame fetched at display size.
pub fn box_down(rgb: &[[f32; 3]], w: usize, h: usize, nw: usize, nh: usize) -> Vec<[f32; 3]> {
    assert_eq!(rgb.len(), w * h);
    let (nw, nh) = (nw.clamp(1, w), nh.clamp(1, h));
    let mut out = vec![[0f32; 3]; nw * nh];
    for oy in 0..nh {
        let (y0, y1) = (oy * h / nh, ((oy + 1) * h / nh).max(oy * h / nh + 1));
        for ox in 0..nw {
            let (x0, x1) = (ox * w / nw, ((ox + 1) * w / nw).max(ox * w / nw + 1));
            let mut acc = [0f32; 3];
            for y in y0..y1 {
                for x in x0..x1 {
                    for (a, v) in acc.iter_mut().zip(rgb[y * w + x]) {
                        *a += v;
                    }
                }
            }
            let n = ((y1 - y0) * (x1 - x0)) as f32;
            out[oy * nw + ox] = acc.map(|a| a / n);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tonemapping_maps_black_white_and_exposure() {
        assert_eq!(tonemap([0.0; 3], 0.0, Tonemap::Clamp), [0, 0, 0]);
        assert_eq!(tonemap([1.0; 3], 0.0, Tonemap::Clamp), [255, 255, 255]);
        // sRGB of 0.5 linear is 188 (0.7354 × 255).
        assert_eq!(tonemap([0.5; 3], 0.0, Tonemap::Clamp), [188; 3]);
        // One stop up doubles the radiance: 0.25 at +1 EV shows as 0.5 does at 0.
        assert_eq!(
            tonemap([0.25; 3], 1.0, Tonemap::Clamp),
            tonemap([0.5; 3], 0.0, Tonemap::Clamp)
        );
        // Non-finite and negative input is black, not garbage.
        assert_eq!(
            tonemap([f32::NAN, -1.0, f32::INFINITY], 0.0, Tonemap::Clamp),
            [0, 0, 0]
        );
    }

    #[test]
    fn aces_rolls_highlights_off_instead_of_clipping() {
        let a = tonemap([1.0; 3], 0.0, Tonemap::Aces)[0];
        let b = tonemap([2.0; 3], 0.0, Tonemap::Aces)[0];
        assert!(a < b && b < 255, "ACES {a} {b}");
        assert_eq!(tonemap([2.0; 3], 0.0, Tonemap::Clamp)[0], 255);
        // Monotonic over a wide range.
        let mut last = 0;
        for i in 0..200 {
            let v = tonemap([i as f32 * 0.05; 3], 0.0, Tonemap::Aces)[0];
            assert!(v >= last);
            last = v;
        }
    }

    #[test]
    fn the_heatmap_scale_and_legend_span_zero_to_the_maximum() {
        let s = SppScale::fit(&[0.0, 3.0, 12.0, f32::NAN]);
        assert_eq!(s.max, 12.0);
        assert_eq!(s.colour(0.0), heat(0.0));
        assert_eq!(s.colour(12.0), heat(1.0));
        assert_eq!(s.colour(99.0), heat(1.0));
        let l = s.legend(4);
        assert_eq!(l.len(), 4);
        assert_eq!((l[0].0, l[3].0), (0.0, 12.0));
        let lum = |c: [u8; 3]| c.iter().map(|&v| v as u32).sum::<u32>();
        assert!(l.windows(2).all(|w| lum(w[0].1) < lum(w[1].1)));
        // An empty frame still has a scale.
        assert_eq!(SppScale::fit(&[0.0, 0.0]).max, 1.0);
    }

    #[test]
    fn the_histogram_counts_every_pixel_once() {
        let h = spp_histogram(&[0.0, 2.0, 2.0, 5.0, f32::NAN, -1.0]);
        assert_eq!(h, vec![1, 0, 2, 0, 0, 1]);
        assert_eq!(spp_histogram(&[]), vec![0]);
    }

    #[test]
    fn the_timeline_scrubs_steps_and_plays_at_the_animation_fps() {
        let mut t = Timeline::new(10, 5, 24.0);
        assert_eq!(t.frame(), 10);
        t.seek(13);
        assert_eq!(t.frame(), 13);
        t.seek(99);
        assert_eq!(t.frame(), 14);
        t.seek(0);
        assert_eq!(t.frame(), 10);
        t.step(-1);
        assert_eq!(t.frame(), 14, "looping wraps backwards");
        t.looping = false;
        t.step(3);
        assert_eq!(t.frame(), 14, "without looping the last frame holds");
        // Playback: 24 fps, 0.5 s → 12 frames → wraps around 5 frames twice plus 2.
        let mut p = Timeline::new(0, 5, 24.0);
        assert!(!p.tick(1.0), "paused does not move");
        p.playing = true;
        assert!(!p.tick(0.02), "less than a frame's time carries over");
        assert!(p.tick(0.5 - 0.02));
        assert_eq!(p.current, 12 % 5);
        // Without looping it stops on the last frame.
        let mut q = Timeline::new(0, 5, 10.0);
        q.looping = false;
        q.playing = true;
        q.tick(10.0);
        assert_eq!(q.current, 4);
        assert!(!q.playing);
    }

    #[test]
    fn the_density_strip_is_brighter_where_frames_have_more_samples() {
        let s = Timeline::density_strip(&[0.0, 5.0, 10.0]);
        assert_eq!(s[0], heat(0.0));
        assert_eq!(s[2], heat(1.0));
        assert_eq!(Timeline::density_strip(&[0.0, 0.0])[1], heat(0.0));
    }
    #[test]
    fn empty_pixels_take_their_nearest_filled_neighbour() {
        // 5×1: filled at 0 (red) and 4 (blue); 1 is nearer red, 3 nearer blue.
        let (r, b) = ([1.0, 0.0, 0.0], [0.0, 0.0, 1.0]);
        let mut rgb = vec![r, [9.0; 3], [9.0; 3], [9.0; 3], b];
        let empty = [false, true, true, true, false];
        fill_empty(5, 1, &mut rgb, &empty);
        assert_eq!(rgb[1], r);
        assert_eq!(rgb[3], b);
        assert!(rgb[2] == r || rgb[2] == b);
        // 2-D: one filled pixel colours the whole frame; filled pixels never change.
        let mut g = vec![[0.0; 3]; 12];
        g[7] = [0.5; 3];
        let mut e = vec![true; 12];
        e[7] = false;
        fill_empty(4, 3, &mut g, &e);
        assert!(g.iter().all(|&c| c == [0.5; 3]));
        // Nothing filled: left alone.
        let mut z = vec![[0.25; 3]; 4];
        fill_empty(2, 2, &mut z, &[true; 4]);
        assert!(z.iter().all(|&c| c == [0.25; 3]));
    }

    #[test]
    fn box_down_averages_whole_blocks_and_keeps_the_mean() {
        let rgb: Vec<[f32; 3]> = (0..16).map(|i| [i as f32; 3]).collect();
        let d = box_down(&rgb, 4, 4, 2, 2);
        assert_eq!(d[0], [(0.0 + 1.0 + 4.0 + 5.0) / 4.0; 3]);
        assert_eq!(d[3], [(10.0 + 11.0 + 14.0 + 15.0) / 4.0; 3]);
        assert_eq!(box_down(&rgb, 4, 4, 9, 9), rgb, "never up-sampled");
        let m = |v: &[[f32; 3]]| v.iter().map(|c| c[0]).sum::<f32>() / v.len() as f32;
        assert_eq!(m(&d), m(&rgb));
    }
}
