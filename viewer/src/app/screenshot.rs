//! `--screenshot`: wait for the asked frame to be on screen, capture it, write PNG and JSON beside it.

use super::*;

impl ViewerApp {
    /// `--screenshot`: once the asked frame has been on screen for two passes, capture the window,
    /// write the PNG and its `.json` (what was shown, where the image lies), then close.
    pub(super) fn screenshot(&mut self, ctx: &egui::Context) {
        match &mut self.shot {
            Shot::Off | Shot::Done => {}
            Shot::Waiting {
                path,
                frame,
                painted,
                since,
            } => {
                let want = frame.or(self.timeline.as_ref().map(|t| t.first));
                let on_screen = self
                    .texture
                    .as_ref()
                    .is_some_and(|(_, k)| Some(k.frame) == want)
                    && self.image_rect.is_some();
                if on_screen {
                    *painted += 1;
                }
                if *painted >= 2 {
                    let s = &self.cache[&want.expect("a frame is on screen")];
                    let ppp = ctx.pixels_per_point();
                    let r = self.image_rect.expect("on screen");
                    let meta = serde_json::json!({
                        "frame": s.frame,
                        "view": self.view.label(),
                        "source": match self.source { Source::Live { .. } => "live", Source::Outputs { .. } => "outputs" },
                        "image_size": [s.w, s.h],
                        "mean_spp": s.mean_spp(),
                        "image_rect": [r.left() * ppp, r.top() * ppp, r.right() * ppp, r.bottom() * ppp],
                        "samples_accepted": self.run.as_ref().map_or(0, |r| r.accepted),
                        "finished": self.run.as_ref().is_some_and(|r| r.finished),
                        "method": self.run.as_ref().map_or("", |r| r.method.as_str()),
                        "estimated_rmse": self.run.as_ref().map_or(0.0, |r| r.estimated_rmse),
                        "predicted_rmse": self.run.as_ref().map_or(0.0, |r| r.predicted_rmse),
                        "has_estimate": !s.estimate.is_empty(),
                    });
                    let (tx, rx) = mpsc::channel();
                    let c = ctx.clone();
                    ctx.request_screenshot(move |img| {
                        let _ = tx.send(img);
                        c.request_repaint();
                    });
                    self.shot = Shot::Taken {
                        path: path.clone(),
                        rx,
                        meta,
                    };
                } else if since.elapsed() > SHOT_PATIENCE {
                    let e = format!(
                        "frame {} was not on screen within {} s",
                        want.map_or("?".into(), |f| f.to_string()),
                        SHOT_PATIENCE.as_secs()
                    );
                    self.fail(e);
                    ctx.send_viewport_cmd(egui::ViewportCommand::Close);
                }
            }
            Shot::Taken { path, rx, meta } => {
                if let Ok(img) = rx.try_recv() {
                    if let Err(e) = save_png(path, &img, meta) {
                        eprintln!("gridlight-viewer: {e}");
                        self.exit_code.store(1, Ordering::SeqCst);
                    }
                    self.shot = Shot::Done;
                    ctx.send_viewport_cmd(egui::ViewportCommand::Close);
                }
            }
        }
        if matches!(self.shot, Shot::Done) && self.exit_code.load(Ordering::SeqCst) != 0 {
            ctx.send_viewport_cmd(egui::ViewportCommand::Close);
        }
    }
}

pub(super) enum Shot {
    Off,
    /// Waiting for frame `frame` to be on screen (`painted` passes so far).
    Waiting {
        path: PathBuf,
        frame: Option<u32>,
        painted: u32,
        since: Instant,
    },
    Taken {
        path: PathBuf,
        rx: mpsc::Receiver<Arc<ColorImage>>,
        meta: serde_json::Value,
    },
    Done,
}

/// How long a `--screenshot` may wait for its frame before giving up with an error.
pub(super) const SHOT_PATIENCE: Duration = Duration::from_secs(120);

pub(super) fn save_png(
    path: &Path,
    img: &ColorImage,
    meta: &serde_json::Value,
) -> Result<(), String> {
    let [w, h] = img.size;
    let bytes: Vec<u8> = img.pixels.iter().flat_map(|c| c.to_array()).collect();
    let buf = image::RgbaImage::from_raw(w as u32, h as u32, bytes)
        .ok_or_else(|| "the screenshot has the wrong number of pixels".to_string())?;
    // Through a temporary name: a test or script never reads half a PNG.
    let tmp = path.with_extension("png.partial");
    buf.save_with_format(&tmp, image::ImageFormat::Png)
        .map_err(|e| format!("{}: {e}", tmp.display()))?;
    let side = path.with_extension("json");
    std::fs::write(&side, serde_json::to_vec_pretty(meta).expect("json"))
        .map_err(|e| format!("{}: {e}", side.display()))?;
    std::fs::rename(&tmp, path).map_err(|e| format!("{}: {e}", path.display()))
}
