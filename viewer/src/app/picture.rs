//! The image: the frame shown as the chosen view (picture, spp, error against a reference), its
//! texture, and the pointer readout.

use super::*;

impl ViewerApp {
    /// The shown frame's reference at the shown size, or why there is none.
    pub(super) fn reference_at(&mut self, s: &Shown) -> Result<Vec<[f32; 3]>, String> {
        if self.reference.is_none() {
            return Err("no --reference given".into());
        }
        let r = match self.refs.get(&s.frame) {
            Some(Ok(r)) => r.clone(),
            Some(Err(e)) => return Err(e.clone()),
            None => {
                let _ = self.reference_of(s.frame);
                return Err("loading the reference…".into());
            }
        };
        let (rw, rh) = (r.width as usize, r.height as usize);
        if (rw, rh) == (s.w, s.h) {
            return Ok(r.rgb.clone());
        }
        let run = self
            .run
            .as_ref()
            .map(|r| (r.width as usize, r.height as usize));
        if Some((rw, rh)) != run {
            return Err(format!(
                "the reference is {rw}x{rh}, the run {}x{}",
                run.map_or(0, |r| r.0),
                run.map_or(0, |r| r.1)
            ));
        }
        Ok(view::box_down(&r.rgb, rw, rh, s.w, s.h))
    }

    /// The shown frame as display pixels for the current view, plus a note for the legend.
    pub(super) fn pixels(&mut self, s: &Shown) -> (Vec<[u8; 4]>, Option<String>) {
        let tm = |c: [f32; 3], ev: f32, op: Tonemap| {
            let [r, g, b] = view::tonemap(c, ev, op);
            [r, g, b, 255]
        };
        let (ev, op) = (self.ev, self.tonemap);
        let colour = |rgb: &[[f32; 3]]| rgb.iter().map(|&c| tm(c, ev, op)).collect::<Vec<_>>();
        match self.view {
            ViewMode::Colour if self.ab => match self.reference_at(s) {
                Ok(r) => (colour(&r), Some("B: the reference".into())),
                Err(e) => (colour(&s.rgb), Some(e)),
            },
            ViewMode::Colour => (colour(&s.rgb), None),
            ViewMode::Spp => {
                let scale = SppScale::fit(&s.spp);
                (
                    s.spp
                        .iter()
                        .map(|&v| {
                            let [r, g, b] = scale.colour(v);
                            [r, g, b, 255]
                        })
                        .collect(),
                    None,
                )
            }
            ViewMode::Mask => (
                s.rgb
                    .iter()
                    .zip(&s.empty)
                    .map(|(&c, &e)| {
                        if e {
                            [255, 140, 0, 255]
                        } else {
                            let [r, g, b, a] = tm(c, ev, op);
                            [r / 3, g / 3, b / 3, a]
                        }
                    })
                    .collect(),
                Some(format!(
                    "{:.1} % of pixels have no sample of their own",
                    100.0 * s.empty.iter().filter(|&&e| e).count() as f64 / s.empty.len() as f64
                )),
            ),
            ViewMode::Estimate if s.estimate.is_empty() => (
                colour(&s.rgb),
                Some("no error estimate: the master sends it for live runs".into()),
            ),
            ViewMode::Estimate => {
                let max = percentile(&s.estimate, 0.99).max(1e-6);
                (
                    s.estimate
                        .iter()
                        .map(|&e| {
                            let [r, g, b] = view::heat(e / max);
                            [r, g, b, 255]
                        })
                        .collect(),
                    Some(format!(
                        "estimated error (std. error of the pixel's mean luminance): black 0 → yellow {max:.4} (99th percentile)"
                    )),
                )
            }
            ViewMode::Error => match self.reference_at(s) {
                Ok(r) => {
                    let err = crate::frame::abs_error(&s.rgb, &r).unwrap_or_default();
                    let max = percentile(&err, 0.99).max(1e-6);
                    (
                        err.iter()
                            .map(|&e| {
                                let [r, g, b] = view::heat(e / max);
                                [r, g, b, 255]
                            })
                            .collect(),
                        Some(format!(
                            "|error|: black 0 → yellow {max:.3} (99th percentile)"
                        )),
                    )
                }
                Err(e) => (colour(&s.rgb), Some(e)),
            },
        }
    }

    pub(super) fn image_ui(&mut self, ui: &mut egui::Ui) {
        let area = ui.available_rect_before_wrap();
        self.view_size = area.size();
        let resp = ui.allocate_rect(area, Sense::click_and_drag());
        let Some(f) = self.timeline.as_ref().map(|t| t.frame()) else {
            ui.painter().text(
                area.center(),
                egui::Align2::CENTER_CENTER,
                "waiting for the master…",
                egui::FontId::proportional(18.0),
                Color32::GRAY,
            );
            return;
        };
        let Some(s) = self.cache.get(&f).cloned() else {
            ui.painter().text(
                area.center(),
                egui::Align2::CENTER_CENTER,
                format!("loading frame {f}…"),
                egui::FontId::proportional(18.0),
                Color32::GRAY,
            );
            self.image_rect = None;
            return;
        };
        let key = TexKey {
            frame: f,
            version: s.version,
            view: self.view,
            ab: self.ab,
            ev: self.ev,
            tonemap: self.tonemap,
            has_reference: self.refs.get(&f).is_some_and(|r| r.is_ok()),
        };
        if self.texture.as_ref().is_none_or(|(_, k)| *k != key) {
            let (px, note) = self.pixels(&s);
            self.note = note;
            let bytes: Vec<u8> = px.into_iter().flatten().collect();
            let img = ColorImage::from_rgba_unmultiplied([s.w, s.h], &bytes);
            match &mut self.texture {
                Some((t, k)) => {
                    t.set(img, TextureOptions::NEAREST);
                    *k = key;
                }
                None => {
                    let t = ui.ctx().load_texture("frame", img, TextureOptions::NEAREST);
                    self.texture = Some((t, key));
                }
            }
            if let Shot::Waiting { painted, .. } = &mut self.shot {
                *painted = 0;
            }
        }
        // Zoom about the pointer, pan by dragging, double-click to fit.
        let aspect = s.w as f32 / s.h as f32;
        if resp.hovered() {
            let scroll = ui.input(|i| i.smooth_scroll_delta.y);
            if scroll != 0.0
                && let Some(p) = resp.hover_pos()
            {
                let z = (self.zoom * (scroll * 0.004).exp()).clamp(0.1, 64.0);
                let c = area.center() + self.pan;
                let before = p - c;
                let after = before * (z / self.zoom);
                self.pan += before - after;
                self.zoom = z;
            }
        }
        if resp.dragged() {
            self.pan += resp.drag_delta();
        }
        if resp.double_clicked() {
            self.zoom = 1.0;
            self.pan = Vec2::ZERO;
        }
        let size = fit(area.size(), aspect) * self.zoom;
        let img_rect = Rect::from_center_size(area.center() + self.pan, size);
        let painter = ui.painter_at(area);
        if let Some((t, _)) = &self.texture {
            painter.image(
                t.id(),
                img_rect,
                Rect::from_min_max(Pos2::ZERO, pos2(1.0, 1.0)),
                Color32::WHITE,
            );
        }
        self.image_rect = Some(img_rect.intersect(area));
        // Legend and notes over the image's corner.
        let mut y = area.top() + 6.0;
        let shade = Color32::from_black_alpha(170);
        if self.view == ViewMode::Spp {
            let scale = SppScale::fit(&s.spp);
            let legend = scale.legend(5);
            painter.rect_filled(
                Rect::from_min_size(
                    pos2(area.left() + 4.0, y - 2.0),
                    vec2(110.0, 16.0 * 5.0 + 4.0),
                ),
                3.0,
                shade,
            );
            for (spp, c) in legend.into_iter().rev() {
                let r = Rect::from_min_size(pos2(area.left() + 8.0, y), vec2(14.0, 14.0));
                painter.rect_filled(r, 0.0, Color32::from_rgb(c[0], c[1], c[2]));
                painter.text(
                    pos2(r.right() + 6.0, y),
                    egui::Align2::LEFT_TOP,
                    format!("{spp:.1} spp"),
                    egui::FontId::monospace(13.0),
                    Color32::WHITE,
                );
                y += 16.0;
            }
            y += 4.0;
        }
        let mut line = |text: String| {
            let g = painter.layout_no_wrap(text, egui::FontId::monospace(13.0), Color32::WHITE);
            let at = pos2(area.left() + 8.0, y);
            painter.rect_filled(
                Rect::from_min_size(at - vec2(4.0, 2.0), g.size() + vec2(8.0, 4.0)),
                3.0,
                shade,
            );
            y += g.size().y + 6.0;
            painter.galley(at, g, Color32::WHITE);
        };
        if let Some(n) = self.note.clone() {
            line(n);
        }
        // Pixel peeping: the hovered pixel's radiance and spp.
        if let Some(p) = resp.hover_pos()
            && img_rect.contains(p)
        {
            let uv = (p - img_rect.min) / img_rect.size();
            let (x, y) = (
                ((uv.x * s.w as f32) as usize).min(s.w - 1),
                ((uv.y * s.h as f32) as usize).min(s.h - 1),
            );
            let i = y * s.w + x;
            let c = s.rgb[i];
            let (rx, ry) = self.run.as_ref().map_or((x, y), |r| {
                (x * r.width as usize / s.w, y * r.height as usize / s.h)
            });
            line(format!(
                "pixel ({rx}, {ry})  rgb {:.4} {:.4} {:.4}  spp {:.1}{}",
                c[0],
                c[1],
                c[2],
                s.spp[i],
                if s.empty[i] {
                    "  (no sample: filled)"
                } else {
                    ""
                }
            ));
        }
    }
}

/// The largest size with `aspect` (w/h) inside `area`.
pub(super) fn fit(area: Vec2, aspect: f32) -> Vec2 {
    let (w, h) = (area.x.max(1.0), area.y.max(1.0));
    if w / h > aspect {
        vec2(h * aspect, h)
    } else {
        vec2(w, w / aspect)
    }
}

pub(super) fn percentile(v: &[f32], q: f64) -> f32 {
    let mut s: Vec<f32> = v.iter().copied().filter(|x| x.is_finite()).collect();
    if s.is_empty() {
        return 0.0;
    }
    s.sort_by(f32::total_cmp);
    s[((s.len() - 1) as f64 * q).round() as usize]
}
