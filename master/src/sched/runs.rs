//! The walks' plumbing MQS, ETPF and AMQS share: a run of one pass's walk as a job's pixels
//! ([`take_run`]), the cells a ledger's piece names ([`walk_cells`]), and the steps of later passes
//! that deep jobs already took ([`Claims`]).

use std::collections::BTreeMap;
use std::ops::Range;

use crate::volume::{Volume, Voxel, Walker};

/// The `count` pixels (mapped by `index`) after the first `skip` cells of `volume`'s walk from padded
/// position `start`, or an error when the walk has fewer (the ledger does not describe this volume).
pub(super) fn walk_cells(
    volume: &Volume,
    start: u64,
    skip: u64,
    count: u64,
    index: impl Fn(Voxel) -> u64,
) -> Result<Vec<u64>, String> {
    if start >= volume.padded_len() {
        return Err(format!(
            "walk position {start} is outside this volume's walk"
        ));
    }
    let mut w = Walker::at(volume, start, 0);
    let mut out = Vec::with_capacity(count as usize);
    let mut seen = 0u64;
    while (out.len() as u64) < count {
        let Some(v) = w.next(volume) else {
            return Err(format!(
                "a run of {count} cells after {skip} from walk position {start} leaves this volume's walk"
            ));
        };
        if seen >= skip {
            out.push(index(v));
        }
        seen += 1;
    }
    Ok(out)
}

/// Up to `n` pixel-samples' worth of pixels (mapped by `index`) from the walk of pass `*pass`, and the
/// passes they cover. A job stays inside one pass, so its pixels share a sample range; when the pass is
/// spent — possibly with only padding cells left — the walk moves on to the next pass. When a fresh pass
/// starts and `n` is at least two whole passes, the job takes the whole pass `k = n / len` times over
/// (passes `p .. p + k`, samples `p·spp .. (p + k)·spp`): on a volume smaller than a worker's appetite
/// that keeps jobs large instead of one round trip per pass, and no pixel gets a pass twice.
///
/// The run never enters walk steps that `claims` holds for its pass (deep jobs took them already) and
/// stops where the next claim begins; it also returns the walk steps it covered and the padded
/// position it started at.
pub(super) fn take_run(
    volume: &Volume,
    walker: &mut Walker,
    pass: &mut u64,
    n: usize,
    claims: &mut Claims,
    start: impl Fn(u64) -> Walker,
    index: impl Fn(Voxel) -> u64,
) -> (Vec<u64>, u64, u64, Range<u64>, u64) {
    let mut pixels = Vec::with_capacity(n.min(volume.len() as usize));
    let mut first = *pass;
    let mut passes = 1;
    let mut steps = 0..0;
    let mut start_pos = walker.pos;
    while pixels.is_empty() {
        claims.skip(volume, *pass, walker);
        if walker.done(volume) {
            *pass += 1;
            *walker = start(*pass);
            claims.drop_before(*pass);
            continue;
        }
        first = *pass;
        let len = volume.len() as usize;
        passes = if walker.steps == 0 && n >= 2 * len {
            let k = (n / len) as u64;
            if claims.any_in(first..first + k) {
                1
            } else {
                k
            }
        } else {
            1
        };
        let take = if passes > 1 { len } else { n };
        let end = claims.next_start(volume, first, walker.steps);
        steps.start = walker.steps;
        start_pos = walker.pos;
        while pixels.len() < take {
            match walker.next_before(volume, end) {
                Some(v) => pixels.push(index(v)),
                None => break,
            }
        }
        steps.end = walker.steps;
    }
    *pass = first + passes - 1;
    (pixels, first, passes, steps, start_pos)
}

/// Walk steps of later passes that deep jobs already took, per pass: start step → end step (steps of
/// that pass's own walk, which starts at its own offset). A pass's claims never overlap: a deep job's
/// run comes from the current pass, whose walk already stepped over every earlier claim.
#[derive(Debug, Default)]
pub(super) struct Claims {
    by_pass: BTreeMap<u64, BTreeMap<u64, u64>>,
}

impl Claims {
    /// Steps `steps` of pass `from`'s walk are taken for `passes` as well.
    pub(super) fn claim(
        &mut self,
        volume: &Volume,
        from: u64,
        steps: Range<u64>,
        passes: Range<u64>,
    ) {
        let p = volume.padded_len();
        let len = steps.end - steps.start;
        if len == 0 {
            return;
        }
        let pos = (volume.pass_offset(from) + steps.start) % p;
        for q in passes {
            let s = (pos + p - volume.pass_offset(q)) % p;
            let m = self.by_pass.entry(q).or_default();
            if s + len <= p {
                m.insert(s, s + len);
            } else {
                m.insert(s, p);
                m.insert(0, s + len - p);
            }
        }
    }

    /// Moves `walker` (in `pass`) past the claims it stands at.
    pub(super) fn skip(&self, volume: &Volume, pass: u64, walker: &mut Walker) {
        let Some(m) = self.by_pass.get(&pass) else {
            return;
        };
        while let Some(&end) = m.get(&walker.steps) {
            let pos = (volume.pass_offset(pass) + end) % volume.padded_len();
            *walker = Walker::at(volume, pos, end);
        }
    }

    /// Where the first claim of `pass` at or after step `steps` begins (the walk's end if none).
    pub(super) fn next_start(&self, volume: &Volume, pass: u64, steps: u64) -> u64 {
        self.by_pass
            .get(&pass)
            .and_then(|m| m.range(steps..).next().map(|(&s, _)| s))
            .unwrap_or(volume.padded_len())
    }

    pub(super) fn drop_before(&mut self, pass: u64) {
        self.by_pass = self.by_pass.split_off(&pass);
    }

    pub(super) fn any_in(&self, passes: Range<u64>) -> bool {
        self.by_pass.range(passes).next().is_some()
    }
}
