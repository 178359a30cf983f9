//! The side and top panels: toolbar, timeline, run status, workers, charts.

use super::*;

impl ViewerApp {
    pub(super) fn toolbar(&mut self, ui: &mut egui::Ui) {
        ui.horizontal(|ui| {
            for (i, v) in ViewMode::ALL.into_iter().enumerate() {
                ui.selectable_value(&mut self.view, v, v.label())
                    .on_hover_text(format!("key {}", i + 1));
            }
            ui.separator();
            ui.add_enabled_ui(self.reference.is_some(), |ui| {
                ui.toggle_value(&mut self.ab, "A/B")
                    .on_hover_text("key B: the reference in place of the render")
                    .on_disabled_hover_text("needs --reference");
            });
            ui.separator();
            ui.add(
                egui::Slider::new(&mut self.ev, -10.0..=10.0)
                    .step_by(0.25)
                    .text("EV"),
            );
            egui::ComboBox::from_id_salt("tonemap")
                .selected_text(match self.tonemap {
                    Tonemap::Clamp => "clamp",
                    Tonemap::Aces => "ACES",
                })
                .show_ui(ui, |ui| {
                    ui.selectable_value(&mut self.tonemap, Tonemap::Clamp, "clamp");
                    ui.selectable_value(&mut self.tonemap, Tonemap::Aces, "ACES");
                });
            ui.separator();
            ui.label(format!("zoom {:.0} %", self.zoom * 100.0));
            if ui
                .button("fit")
                .on_hover_text("key F, or double-click")
                .clicked()
            {
                self.zoom = 1.0;
                self.pan = Vec2::ZERO;
            }
            if let Source::Live { full_wanted, .. } = &self.source {
                let shown = self
                    .timeline
                    .as_ref()
                    .and_then(|t| self.cache.get(&t.frame()));
                let label = match (full_wanted, shown) {
                    (Some((_, at)), Some(c)) if c.full && c.received >= *at => "full resolution ✓",
                    (Some(_), _) => "full resolution…",
                    _ => "full resolution",
                };
                if ui
                    .button(label)
                    .on_hover_text(
                        "key R: fetch this frame whole, every pixel (a paper-sized run shows \
                         previews read from a subset of its pixels; this takes seconds there)",
                    )
                    .clicked()
                {
                    self.ask_full_resolution();
                }
            }
        });
    }

    /// The frame on screen, fetched whole once more and kept until the frame changes.
    pub(super) fn ask_full_resolution(&mut self) {
        let Some(f) = self.timeline.as_ref().map(|t| t.frame()) else {
            return;
        };
        if let Source::Live { full_wanted, .. } = &mut self.source {
            // What is on screen stays there until the whole frame arrives.
            *full_wanted = Some((f, Instant::now()));
        }
    }

    pub(super) fn timeline_ui(&mut self, ui: &mut egui::Ui) {
        let (Some(t), Some(run)) = (&mut self.timeline, &self.run) else {
            ui.label("waiting for the run's shape…");
            return;
        };
        ui.horizontal(|ui| {
            if ui
                .button(if t.playing { "pause" } else { "play" })
                .on_hover_text("space")
                .clicked()
            {
                t.playing = !t.playing;
            }
            ui.checkbox(&mut t.looping, "loop");
            ui.label(format!(
                "frame {} ({} of {}) · {} fps",
                t.frame(),
                t.current + 1,
                t.frames,
                t.fps
            ));
            if let Some(s) = self.cache.get(&t.frame()) {
                ui.label(format!(
                    "· {:.2} mean spp{}",
                    s.mean_spp(),
                    if s.full { "" } else { " (at display size)" }
                ));
            }
        });
        // The scrubber: one cell per frame coloured by its mean spp, the playhead on top.
        let (rect, resp) =
            ui.allocate_exact_size(vec2(ui.available_width(), 28.0), Sense::click_and_drag());
        let strip = Timeline::density_strip(&run.frame_mean_spp);
        let painter = ui.painter_at(rect);
        let n = t.frames as usize;
        let cell = rect.width() / n as f32;
        for i in 0..n {
            let c = strip.get(i).copied().unwrap_or([40, 40, 40]);
            let r = Rect::from_min_size(
                pos2(rect.left() + i as f32 * cell, rect.top()),
                vec2(cell.max(1.0), rect.height()),
            );
            painter.rect_filled(r, 0.0, Color32::from_rgb(c[0], c[1], c[2]));
        }
        let x = rect.left() + (t.current as f32 + 0.5) * cell;
        painter.line_segment(
            [pos2(x, rect.top()), pos2(x, rect.bottom())],
            egui::Stroke::new(2.0, Color32::WHITE),
        );
        if let Some(p) = resp.interact_pointer_pos()
            && (resp.dragged() || resp.clicked())
        {
            let i = ((p.x - rect.left()) / cell)
                .floor()
                .clamp(0.0, n as f32 - 1.0) as u32;
            t.seek(t.first + i);
        }
        resp.on_hover_text("drag to scrub · ←/→ step · colour: the frame's mean spp");
    }

    pub(super) fn status_ui(&mut self, ui: &mut egui::Ui) {
        ui.heading("Run");
        match &self.source {
            Source::Live { conn, .. } => {
                let over = self.run.as_ref().is_some_and(|r| r.finished);
                let (text, colour) = match conn {
                    Connection::Lost(_) if over => (
                        "the run is over and its master has gone: frames as last fetched"
                            .to_string(),
                        Color32::LIGHT_BLUE,
                    ),
                    Connection::Connecting => ("connecting…".to_string(), Color32::YELLOW),
                    Connection::Connected => ("connected".to_string(), Color32::LIGHT_GREEN),
                    Connection::Lost(e) => (
                        format!("connection lost: {e} — reconnecting"),
                        Color32::LIGHT_RED,
                    ),
                    Connection::Unauthenticated => (
                        "the master refused the token".to_string(),
                        Color32::LIGHT_RED,
                    ),
                };
                ui.label(RichText::new(text).color(colour));
            }
            Source::Outputs { outputs, .. } => {
                ui.label(format!("finished outputs in {}", outputs.dir.display()));
            }
        }
        let Some(r) = &self.run else { return };
        let total = (r.accepted + r.rejected + r.lost).max(1) as f64;
        let pct = |v: u64| 100.0 * v as f64 / total;
        egui::Grid::new("status").num_columns(2).show(ui, |ui| {
            let mut row = |k: &str, v: String| {
                ui.label(k);
                ui.label(v);
                ui.end_row();
            };
            row("method", format!("{} · faults {}", r.method, r.faults));
            row(
                "volume",
                format!("{}×{} × {} frames", r.width, r.height, r.frames),
            );
            if r.finished {
                row("time", format!("finished ({:.1} s deadline)", r.deadline_s));
            } else {
                row(
                    "time left",
                    format!(
                        "{:.1} s of {:.1} s ({:.1} s elapsed)",
                        r.time_left_s.max(0.0),
                        r.deadline_s,
                        r.elapsed_s
                    ),
                );
            }
            row(
                "passes",
                if r.spp_per_pass > 0 {
                    format!("{} ({} spp each)", r.passes, r.spp_per_pass)
                } else {
                    r.passes.to_string()
                },
            );
            row(
                "accepted",
                format!("{} ({:.1} %)", r.accepted, pct(r.accepted)),
            );
            row(
                "rejected",
                format!("{} ({:.1} %)", r.rejected, pct(r.rejected)),
            );
            row("lost", format!("{} ({:.1} %)", r.lost, pct(r.lost)));
            if r.estimated_rmse > 0.0 {
                row(
                    "est. error",
                    if r.predicted_rmse > 0.0 && !r.finished {
                        format!(
                            "RMSE {:.5} now, {:.5} predicted at the deadline",
                            r.estimated_rmse, r.predicted_rmse
                        )
                    } else {
                        format!("RMSE {:.5}", r.estimated_rmse)
                    },
                );
            }
        });
        if let Some(e) = &self.error {
            ui.label(RichText::new(e).color(Color32::LIGHT_RED));
        }
    }

    pub(super) fn workers_ui(&self, ui: &mut egui::Ui) {
        ui.heading("Workers");
        let Some(r) = &self.run else { return };
        if r.workers.is_empty() {
            ui.label(if matches!(self.source, Source::Live { .. }) {
                "none connected"
            } else {
                "(a finished run has no live workers)"
            });
            return;
        }
        egui::ScrollArea::vertical()
            .id_salt("workers")
            .max_height(140.0)
            .show(ui, |ui| {
                egui::Grid::new("workers").striped(true).show(ui, |ui| {
                    for h in [
                        "name",
                        "adapter",
                        "traversal",
                        "M samples/s",
                        "last seen",
                        "jobs",
                    ] {
                        ui.label(RichText::new(h).strong());
                    }
                    ui.end_row();
                    let mut ws: Vec<&v1::WorkerStatus> = r.workers.iter().collect();
                    ws.sort_by(|a, b| a.name.cmp(&b.name).then(a.id.cmp(&b.id)));
                    for w in ws {
                        ui.label(&w.name);
                        ui.label(&w.adapter);
                        // Workers before the field report nothing.
                        ui.label(if w.traversal.is_empty() {
                            "?"
                        } else {
                            &w.traversal
                        });
                        ui.label(format!("{:.2}", w.rate / 1e6));
                        ui.label(format!("{:.1} s ago", w.last_seen_s_ago));
                        ui.label(w.jobs_done.to_string());
                        ui.end_row();
                    }
                });
            });
    }

    pub(super) fn plots_ui(&self, ui: &mut egui::Ui) {
        let (Some(r), Some(t)) = (&self.run, &self.timeline) else {
            return;
        };
        let current = t.frame() as f64;
        if self.reference.is_some() {
            ui.heading("RMSE per frame");
            let mut pts: Vec<[f64; 2]> = self.rmse.iter().map(|(&f, &e)| [f as f64, e]).collect();
            pts.sort_by(|a, b| a[0].total_cmp(&b[0]));
            let mean = if pts.is_empty() {
                f64::NAN
            } else {
                pts.iter().map(|p| p[1]).sum::<f64>() / pts.len() as f64
            };
            ui.label(format!(
                "{} of {} frames measured · mean {mean:.5}",
                pts.len(),
                r.frames
            ));
            Plot::new("rmse")
                .height(150.0)
                .allow_scroll(false)
                .x_axis_label("frame")
                .y_axis_label("RMSE")
                .include_y(0.0)
                .show(ui, |p| {
                    p.line(Line::new("RMSE", PlotPoints::from(pts)));
                    p.vline(VLine::new("shown", current));
                });
        } else {
            ui.heading("Mean spp per frame");
            ui.label("(RMSE needs --reference)");
            let pts: Vec<[f64; 2]> = r
                .frame_mean_spp
                .iter()
                .enumerate()
                .map(|(i, &s)| [(r.first_frame + i as u32) as f64, s])
                .collect();
            Plot::new("spp")
                .height(150.0)
                .allow_scroll(false)
                .x_axis_label("frame")
                .y_axis_label("mean spp")
                .include_y(0.0)
                .show(ui, |p| {
                    p.line(Line::new("mean spp", PlotPoints::from(pts)));
                    p.vline(VLine::new("shown", current));
                });
        }
        ui.heading("Pixels per spp (this frame)");
        if let Some(s) = self.cache.get(&t.frame()) {
            let h = view::spp_histogram(&s.spp);
            ui.label(if s.full {
                format!("{}×{}", s.w, s.h)
            } else {
                format!("at display size {}×{} (box-filtered spp)", s.w, s.h)
            });
            let bars: Vec<Bar> = h
                .iter()
                .enumerate()
                .map(|(spp, &n)| Bar::new(spp as f64, n as f64).width(0.9))
                .collect();
            Plot::new("histogram")
                .height(150.0)
                .allow_scroll(false)
                .x_axis_label("spp")
                .y_axis_label("pixels")
                .show(ui, |p| p.bar_chart(BarChart::new("pixels", bars)));
        }
    }
}
