//! Equal Time Per Frame ([`Etpf`]), the paper's baseline: frame f is rendered only during the f-th of
//! F equal slices of the time results are accepted for, split quasi-randomly by its own 2-D walk.

use super::runs::{Claims, take_run, walk_cells};
use super::{Book, JobSizing, Scheduler};
use crate::job::{Cursor, Job, Origin, Replayed, WorkerId};
use crate::keys::SchedulerState;
use crate::volume::{Volume, Voxel, Walker};

/// The start of pass `pass` of frame `frame`'s 2-D walk: each frame's walk starts at its own offset,
/// so frames cut short by their slice have holes in different places and the spatio-temporal
/// reconstruction can borrow from a neighbouring frame (with one offset for all, every frame of a pass
/// had the same hole pattern).
fn frame_walker(frame_volume: &Volume, frame: u32, pass: u64) -> Walker {
    let p = frame_volume.padded_len();
    let shift = (frame as u64 + 1).wrapping_mul(0xD1B5_4A32_D192_ED03) >> 17;
    Walker::at(
        frame_volume,
        (frame_volume.pass_offset(pass) + shift) % p,
        0,
    )
}

/// Equal Time Per Frame: the time results are accepted for (`accept_until`: the deadline less the
/// outputs' reserve) in F equal slices, each frame rendered only in its own.
#[derive(Debug)]
pub struct Etpf {
    volume: Volume,
    /// The 2-D walk of one frame (W×H×1).
    frame_volume: Volume,
    spp_per_pass: u32,
    /// Seconds since the start after which no result is accepted: what the slices divide.
    accept_until: f64,
    book: Book,
    pass: Vec<u64>,
    next_pass: Vec<u64>,
    /// Each frame's walk where it stands: a frame whose slice comes again (a resumed run with a later
    /// deadline) continues its pass instead of leaving the rest of it unrendered.
    walkers: Vec<Walker>,
}

impl Etpf {
    pub fn new(
        volume: Volume,
        spp_per_pass: u32,
        accept_until: f64,
        sizing: JobSizing,
        state: Option<&SchedulerState>,
    ) -> Self {
        let frame_volume = Volume::new(volume.width, volume.height, 1)
            .expect("a frame of a valid volume is valid");
        let f = volume.frames as usize;
        let (next_pass, next_job_id) = match state {
            Some(s) if s.next_pass.len() == f => (s.next_pass.clone(), s.next_job_id),
            _ => (vec![0; f], state.map_or(0, |s| s.next_job_id)),
        };
        let walkers = (0..f)
            .map(|i| frame_walker(&frame_volume, i as u32, next_pass[i]))
            .collect();
        Etpf {
            volume,
            frame_volume,
            spp_per_pass,
            accept_until,
            book: Book::new(sizing, next_job_id),
            pass: next_pass.clone(),
            next_pass,
            walkers,
        }
    }

    fn slice_of(&self, now: f64) -> u32 {
        let slice = self.accept_until / self.volume.frames as f64;
        ((now / slice).floor().max(0.0) as u32).min(self.volume.frames - 1)
    }
}

impl Scheduler for Etpf {
    fn next_job(&mut self, worker: WorkerId, now: f64) -> Option<Job> {
        if now >= self.accept_until {
            return None;
        }
        let f = self.slice_of(now);
        let slice_end = (f + 1) as f64 * self.accept_until / self.volume.frames as f64;
        // Another frame's lost work too: its pixels' sample indices stay contiguous, and it costs
        // the current slice only what the loss cost that frame's.
        let limit = slice_end.min(self.accept_until);
        if let Some(job) = self.book.redo_job(worker, now, limit, self.volume.len()) {
            return Some(job);
        }
        let n = self
            .book
            .sizer
            .pixels_for(worker, self.spp_per_pass, now, limit);
        if n == 0 {
            return None;
        }
        let fi = f as usize;
        let volume = &self.volume;
        // ETPF's jobs stay one pass deep: its slices are short, and a frame's walk is small.
        let (pixels, pass, passes, _, start) = take_run(
            &self.frame_volume,
            &mut self.walkers[fi],
            &mut self.pass[fi],
            n,
            &mut Claims::default(),
            |p| frame_walker(&self.frame_volume, f, p),
            |v| volume.index(Voxel { frame: f, ..v }),
        );
        let w = self.walkers[fi];
        let origin = Origin {
            frame: Some(f),
            start,
            skip: 0,
            redo_of: None,
            cursor: Some(Cursor {
                pass: self.pass[fi],
                pos: w.pos,
                steps: w.steps,
                claim_from: w.steps,
                claim_until: self.pass[fi] + 1,
            }),
        };
        let job = self.book.walk_job(
            worker,
            (pixels, pass, passes),
            self.spp_per_pass,
            now,
            origin,
        )?;
        self.next_pass[fi] = self.next_pass[fi].max(self.pass[fi] + 1);
        Some(job)
    }

    fn retry_at(&self, now: f64) -> Option<f64> {
        // The next slice may have room when this one has not.
        let slice = self.accept_until / self.volume.frames as f64;
        let next = ((now / slice).floor() + 1.0) * slice;
        (next < self.accept_until).then_some(next)
    }

    fn passes(&self) -> u64 {
        self.next_pass.iter().sum()
    }

    fn state(&self) -> SchedulerState {
        SchedulerState {
            next_pass: self.next_pass.clone(),
            next_job_id: self.book.next_job_id(),
        }
    }

    fn book(&self) -> &Book {
        &self.book
    }

    fn book_mut(&mut self) -> &mut Book {
        &mut self.book
    }

    fn restore(&mut self, r: &Replayed) -> Result<(), String> {
        let (fv, volume) = (&self.frame_volume, &self.volume);
        let frames = volume.frames;
        let frame_of = |f: Option<u32>, what: &str| match f {
            Some(f) if f < frames => Ok(f),
            Some(f) => Err(format!("{what} names frame {f} of a run of {frames}")),
            None => Err(format!(
                "{what} came from the volume's walk (MQS), not a frame's"
            )),
        };
        for p in &r.pieces {
            frame_of(p.frame, &format!("job {}", p.job))?;
        }
        self.book.restore_redo(
            &r.pieces,
            |p| {
                let f = p.frame.expect("checked above");
                walk_cells(fv, p.start, p.skip, p.count, |v| {
                    volume.index(Voxel { frame: f, ..v })
                })
            },
            |_| None,
        )?;
        for (&f, c) in &r.cursors {
            let f = frame_of(f, "a walk position")? as usize;
            if c.pos >= fv.padded_len() || c.steps > fv.padded_len() {
                return Err(format!("walk position {} is outside a frame's walk", c.pos));
            }
            self.pass[f] = c.pass;
            self.walkers[f] = Walker::at(fv, c.pos, c.steps);
            self.next_pass[f] = self.next_pass[f].max(c.pass + 1);
        }
        self.book.ids_after(r.max_id);
        Ok(())
    }
}
