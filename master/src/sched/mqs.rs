//! The paper's Multi-frame Quasi-random Scheduler ([`Mqs`]): jobs are consecutive runs of the current
//! pass's walk over the whole volume.

use super::runs::{Claims, take_run, walk_cells};
use super::{Book, JobSizing, Scheduler};
use crate::job::{Cursor, Job, Origin, Replayed, WorkerId};
use crate::keys::SchedulerState;
use crate::volume::{Volume, Walker};

/// The paper's Multi-frame Quasi-random Scheduler.
#[derive(Debug)]
pub struct Mqs {
    volume: Volume,
    spp_per_pass: u32,
    /// Seconds since the start after which no result is accepted.
    accept_until: f64,
    book: Book,
    pass: u64,
    walker: Walker,
    /// The first pass no job has come from yet (persisted before a pass's first job is issued).
    next_pass: u64,
    /// Set when the store keeps walk order: jobs then name their records.
    order: Option<std::sync::Arc<crate::walk::WalkOrder>>,
    /// Walk steps of later passes that deep jobs took.
    claims: Claims,
}

impl Mqs {
    pub fn new(
        volume: Volume,
        spp_per_pass: u32,
        accept_until: f64,
        sizing: JobSizing,
        state: Option<&SchedulerState>,
    ) -> Self {
        let (pass, next_job_id) = match state {
            Some(s) => (s.next_pass.first().copied().unwrap_or(0), s.next_job_id),
            None => (0, 0),
        };
        let walker = volume.walker(pass);
        Mqs {
            volume,
            spp_per_pass,
            accept_until,
            book: Book::new(sizing, next_job_id),
            pass,
            walker,
            next_pass: pass,
            order: None,
            claims: Claims::default(),
        }
    }
}

impl Scheduler for Mqs {
    fn next_job(&mut self, worker: WorkerId, now: f64) -> Option<Job> {
        let depth = self.book.sizer.depth(
            worker,
            self.spp_per_pass,
            now,
            self.accept_until,
            self.volume.len(),
        );
        if now >= self.accept_until {
            return None;
        }
        if let Some(job) = self
            .book
            .redo_job(worker, now, self.accept_until, self.volume.len())
        {
            return Some(job);
        }
        let n =
            self.book
                .sizer
                .pixels_for(worker, depth * self.spp_per_pass, now, self.accept_until);
        if n == 0 {
            return None;
        }
        let volume = &self.volume;
        let (pixels, pass, mut passes, steps, start) = take_run(
            volume,
            &mut self.walker,
            &mut self.pass,
            n,
            &mut self.claims,
            |p| volume.walker(p),
            |v| volume.index(v),
        );
        let mut claim_until = pass + 1;
        if passes == 1 && depth > 1 {
            passes = depth as u64;
            claim_until = pass + passes;
            self.claims
                .claim(volume, pass, steps.clone(), pass + 1..claim_until);
        }
        let origin = Origin {
            frame: None,
            start,
            skip: 0,
            redo_of: None,
            cursor: Some(Cursor {
                pass: self.pass,
                pos: self.walker.pos,
                steps: self.walker.steps,
                claim_from: steps.start,
                claim_until,
            }),
        };
        let mut job = self.book.walk_job(
            worker,
            (pixels, pass, passes),
            self.spp_per_pass,
            now,
            origin,
        )?;
        // take_run's pixels are consecutive cells of one pass's walk: consecutive records, wrapping
        // from the last to the first once at most, where records follow the walk. One rank names them
        // all (grouped records are one run per group: the store finds those itself).
        job.first_record = self.order.as_ref().and_then(|o| o.run_start(job.pixels[0]));
        self.next_pass = self.next_pass.max(pass + passes);
        Some(job)
    }

    fn retry_at(&self, _now: f64) -> Option<f64> {
        None
    }

    fn passes(&self) -> u64 {
        self.next_pass
    }

    fn state(&self) -> SchedulerState {
        SchedulerState {
            next_pass: vec![self.next_pass],
            next_job_id: self.book.next_job_id(),
        }
    }

    fn book(&self) -> &Book {
        &self.book
    }

    fn book_mut(&mut self) -> &mut Book {
        &mut self.book
    }

    fn use_walk_order(&mut self, order: std::sync::Arc<crate::walk::WalkOrder>) {
        self.order = Some(order);
    }

    fn restore(&mut self, r: &Replayed) -> Result<(), String> {
        let volume = &self.volume;
        if let Some(p) = r.pieces.iter().find(|p| p.frame.is_some()) {
            return Err(format!(
                "job {} came from a frame's walk (ETPF), not MQS's",
                p.job
            ));
        }
        let order = self.order.clone();
        self.book.restore_redo(
            &r.pieces,
            |p| walk_cells(volume, p.start, p.skip, p.count, |v| volume.index(v)),
            |q| order.as_ref().and_then(|o| o.run_start(q)),
        )?;
        if let Some(c) = r.cursors.get(&None) {
            if c.pos >= volume.padded_len() || c.steps > volume.padded_len() {
                return Err(format!(
                    "walk position {} is outside this volume's walk",
                    c.pos
                ));
            }
            self.pass = c.pass;
            self.walker = Walker::at(volume, c.pos, c.steps);
        }
        for (pass, steps, passes) in &r.claims {
            if passes.end > self.pass {
                self.claims
                    .claim(volume, *pass, steps.clone(), passes.clone());
            }
        }
        self.claims.drop_before(self.pass);
        if r.cursors.contains_key(&None) {
            // Jobs came from the cursor's pass (a pass-deep job's later passes are in the header).
            self.next_pass = self.next_pass.max(self.pass + 1);
        }
        self.book.ids_after(r.max_id);
        Ok(())
    }
}
