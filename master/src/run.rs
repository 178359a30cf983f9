//! Finishing a run: reconstruct every frame from the store and write the outputs — per frame
//! `frame_NNNN.exr` (R, G, B mean radiance, spp, reconstructed) and a tonemapped `frame_NNNN.png` —
//! and `summary.json`, the files of the frame-file contract ([`gridlight_frames`]).

use std::path::Path;

use gridlight_frames::Summary;

use crate::keys::Reconstruction;
use crate::recon::{FrameWindow, Reconstructed, each_frame, each_window};
use crate::store::{FrameSnapshot, Store};

/// Facts about the run that the store does not hold.
#[derive(Clone, Debug)]
pub struct RunFacts {
    pub deadline_s: f64,
    pub elapsed_s: f64,
    pub passes: u64,
    /// The animation's frame rate (for players and the viewer's timeline).
    pub fps: f32,
}

#[derive(Debug, thiserror::Error)]
pub enum OutputError {
    #[error("{path}: {message}")]
    Write { path: String, message: String },
    #[error(transparent)]
    File(#[from] gridlight_frames::FramesError),
    #[error("reading the frames back from the store: {0}")]
    Store(#[from] crate::store::StoreError),
}

/// Writes `frame_NNNN.exr` and `frame_NNNN.png` for absolute frame number `frame`: `spp` is the
/// frame's sample counts as the store holds them, `rec` its reconstruction.
pub fn write_frame(
    dir: &Path,
    frame: u32,
    size: (u32, u32),
    spp: &[u32],
    rec: &Reconstructed,
) -> Result<(), OutputError> {
    assert_eq!(
        spp.len(),
        size.0 as usize * size.1 as usize,
        "one count per pixel"
    );
    Ok(gridlight_frames::write_frame(
        dir,
        frame,
        size,
        &rec.rgb,
        spp,
        &rec.filled,
    )?)
}

pub fn write_summary(dir: &Path, s: &Summary) -> Result<(), OutputError> {
    Ok(gridlight_frames::write_summary(dir, s)?)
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
        accounting: st.accounting,
        passes: facts.passes,
        spp_per_pass: k.spp_per_pass,
        fps: facts.fps,
        reconstruction: how.label().into(),
        sampler: k.scene.sampler.label().into(),
        lost_work: k.lost_work.label().into(),
        min_spp: u32::MAX,
        max_spp: 0,
        ..Summary::default()
    };
    let mut total = 0u64;
    let reconstructed = std::sync::atomic::AtomicU64::new(0);
    let mut frames = store.frames()?;
    let mut tally = |cur: &FrameSnapshot| {
        let frame_total: u64 = cur.spp.iter().map(|&c| c as u64).sum();
        total += frame_total;
        s.min_spp = s.min_spp.min(*cur.spp.iter().min().unwrap());
        s.max_spp = s.max_spp.max(*cur.spp.iter().max().unwrap());
        s.frame_mean_spp
            .push(frame_total as f64 / cur.spp.len() as f64);
    };
    let count_filled = |rec: &Reconstructed| {
        let n = rec.filled.iter().filter(|&&b| b).count() as u64;
        reconstructed.fetch_add(n, std::sync::atomic::Ordering::Relaxed);
    };
    let size = (k.width, k.height);
    let writers = output_writers();
    if writers <= 1 {
        each_frame(
            k.frames,
            how,
            |f| frames.take(f).map_err(OutputError::from),
            |f, cur, rec| {
                write_frame(dir, k.first_frame + f, size, &cur.spp, rec)?;
                tally(cur);
                count_filled(rec);
                Ok(())
            },
        )?;
    } else {
        // Reading the store back stays on this thread (frames come out in order, each read once);
        // reconstructing, encoding and writing, most of a frame's time, go to `writers` threads
        // behind a queue as deep as there are writers. Each queued frame shares its neighbours'
        // snapshots (about 12.6 MB a frame at 1024×768), so about 2 × writers + 2 frames are held.
        let failed = std::sync::atomic::AtomicBool::new(false);
        let (tx, rx) = std::sync::mpsc::sync_channel::<(u32, FrameWindow)>(writers);
        // The writers own the queue's far end: when the last one has stopped (each stops at its
        // first error), it is dropped and a send here fails instead of waiting on a full queue.
        let rx = std::sync::Arc::new(std::sync::Mutex::new(rx));
        std::thread::scope(|scope| -> Result<(), OutputError> {
            let failed = &failed;
            let count_filled = &count_filled;
            let handles = (0..writers)
                .map(|i| {
                    let rx = rx.clone();
                    std::thread::Builder::new()
                        .name(format!("output-writer-{i}"))
                        .spawn_scoped(scope, move || -> Result<(), OutputError> {
                            loop {
                                let next = rx.lock().expect("no writer panics holding it").recv();
                                let Ok((f, window)) = next else {
                                    return Ok(());
                                };
                                let rec = window.reconstruct(how);
                                count_filled(&rec);
                                let spp = &window.cur.spp;
                                if let Err(e) = write_frame(dir, f, size, spp, &rec) {
                                    failed.store(true, std::sync::atomic::Ordering::Relaxed);
                                    return Err(e);
                                }
                            }
                        })
                        .map_err(|e| OutputError::Write {
                            path: dir.display().to_string(),
                            message: format!("cannot start an output writer: {e}"),
                        })
                })
                .collect::<Result<Vec<_>, _>>()?;
            drop(rx);
            let read = each_window(
                k.frames,
                |f| frames.take(f).map_err(|e| Some(OutputError::from(e))),
                |f, window| {
                    tally(&window.cur);
                    // A writer that failed has its error returned below; stop reading.
                    if failed.load(std::sync::atomic::Ordering::Relaxed)
                        || tx.send((k.first_frame + f, window)).is_err()
                    {
                        return Err(None);
                    }
                    Ok(())
                },
            );
            drop(tx);
            // A writer's error first: it is why the reading stopped, if it did.
            for h in handles {
                h.join().expect("an output writer panicked")?;
            }
            read.map_err(|e: Option<OutputError>| {
                e.unwrap_or_else(|| OutputError::Write {
                    path: dir.display().to_string(),
                    message: "the output writers stopped".into(),
                })
            })
        })?;
    }
    s.reconstructed_pixels = reconstructed.into_inner();
    s.mean_spp = total as f64 / store.pixels() as f64;
    write_summary(dir, &s)?;
    Ok(s)
}

/// Threads that encode and write frames: one per core this process may run on, at most four (past
/// that the disk and the one reading thread set the pace). One core writes on the reading thread.
pub fn output_writers() -> usize {
    std::thread::available_parallelism()
        .map_or(1, |n| n.get())
        .min(4)
}
