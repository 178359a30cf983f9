//! The work ledger: every job handed out and every result applied, appended beside the store, so
//! that a resumed run hands out again exactly the work a stop cut off — and nothing else.
//!
//! Without it a stopped master forgot its leases, its queue of lost work ([`crate::sched`]'s `Redo`)
//! and where the current pass's walk stood, and a resumed run began a fresh pass: every pixel the
//! interrupted pass had not reached yet, and every job in flight, became a hole in its pixels' sample
//! indices — what costs an Owen-scrambled Sobol sequence far more than its samples.
//!
//! ```text
//! 0    "GRIDLLDG", version u32, record size u32
//! 16   records of RECORD bytes, each: kind, flags, fields (little-endian), FNV-1a of the rest
//! ```
//!
//! [`Entry::Issue`] describes a job by where it lies in the walks ([`Origin`]): a few numbers, however
//! many pixels it holds. [`Entry::Done`] names a job whose result is about to be applied. Rejected and
//! lost results need no entry: whatever was issued and is not done is outstanding.
//!
//! The ordering that makes it safe: the ingestion thread writes a job's `Done` and syncs the ledger
//! *before* it applies the job's records ([`Ledger::sync`]), and every `Issue` is written before its
//! job can come back. However the master stops — killed, or the machine losing power — a result in the
//! records is `Done` in the ledger, so it is never handed out twice; at worst a result the ledger calls
//! done never reached the records (a hole, and the counters are recounted from the records). A record
//! torn by a crash can only be the last one: it is dropped.
//!
//! [`replay`] gives what a resume needs ([`Replayed`]): the outstanding work as [`Piece`]s (a re-issued job covers part
//! of the job it came from, so each job's share is its rectangle of cells × samples less its
//! re-issued parts), each walk's last position, the later passes' claims, and the highest job id.

use std::collections::HashMap;
use std::fs::{File, OpenOptions};
use std::io::{Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

use crate::job::{Cursor, Job, Origin, Piece, Replayed};

const MAGIC: &[u8; 8] = b"GRIDLLDG";
const VERSION: u32 = 1;
const HEADER: usize = 16;
/// Bytes a record takes: 96 of fields and an 8-byte checksum.
pub const RECORD: usize = 104;

const ISSUE: u8 = 1;
const DONE: u8 = 2;
const HAS_FRAME: u8 = 1;
const HAS_PARENT: u8 = 2;
const HAS_CURSOR: u8 = 4;

/// One line of the ledger.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Entry {
    Issue(Issued),
    /// The result of this job is being applied to the store.
    Done(u64),
}

/// A job as the ledger keeps it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Issued {
    pub id: u64,
    pub origin: Origin,
    pub count: u32,
    pub first_sample: u32,
    pub spp: u32,
}

impl Entry {
    pub fn issue(job: &Job) -> Entry {
        Entry::Issue(Issued {
            id: job.id,
            origin: job.origin,
            count: u32::try_from(job.pixels.len()).expect("a job holds fewer than 2^32 pixels"),
            first_sample: job.first_sample,
            spp: job.spp,
        })
    }

    pub fn encode(&self) -> [u8; RECORD] {
        let mut b = [0u8; RECORD];
        match self {
            Entry::Done(id) => {
                b[0] = DONE;
                b[8..16].copy_from_slice(&id.to_le_bytes());
            }
            Entry::Issue(i) => {
                b[0] = ISSUE;
                let o = &i.origin;
                let mut flags = 0;
                if let Some(f) = o.frame {
                    flags |= HAS_FRAME;
                    b[4..8].copy_from_slice(&f.to_le_bytes());
                }
                if let Some(p) = o.redo_of {
                    flags |= HAS_PARENT;
                    b[48..56].copy_from_slice(&p.to_le_bytes());
                }
                b[1] = flags;
                b[8..16].copy_from_slice(&i.id.to_le_bytes());
                b[16..24].copy_from_slice(&o.start.to_le_bytes());
                b[24..32].copy_from_slice(&o.skip.to_le_bytes());
                b[32..36].copy_from_slice(&i.count.to_le_bytes());
                b[36..40].copy_from_slice(&i.first_sample.to_le_bytes());
                b[40..44].copy_from_slice(&i.spp.to_le_bytes());
                if let Some(c) = o.cursor {
                    b[1] |= HAS_CURSOR;
                    for (k, v) in [c.pass, c.pos, c.steps, c.claim_from, c.claim_until]
                        .into_iter()
                        .enumerate()
                    {
                        b[56 + 8 * k..64 + 8 * k].copy_from_slice(&v.to_le_bytes());
                    }
                }
            }
        }
        let sum = fnv1a(&b[..RECORD - 8]);
        b[RECORD - 8..].copy_from_slice(&sum.to_le_bytes());
        b
    }

    /// `None`: not a record (torn, damaged, or of an unknown kind).
    pub fn decode(b: &[u8]) -> Option<Entry> {
        if b.len() != RECORD || fnv1a(&b[..RECORD - 8]).to_le_bytes() != b[RECORD - 8..] {
            return None;
        }
        let u64_at = |k: usize| u64::from_le_bytes(b[k..k + 8].try_into().unwrap());
        let u32_at = |k: usize| u32::from_le_bytes(b[k..k + 4].try_into().unwrap());
        let flags = b[1];
        match b[0] {
            DONE => Some(Entry::Done(u64_at(8))),
            ISSUE => Some(Entry::Issue(Issued {
                id: u64_at(8),
                origin: Origin {
                    frame: (flags & HAS_FRAME != 0).then(|| u32_at(4)),
                    start: u64_at(16),
                    skip: u64_at(24),
                    redo_of: (flags & HAS_PARENT != 0).then(|| u64_at(48)),
                    cursor: (flags & HAS_CURSOR != 0).then(|| Cursor {
                        pass: u64_at(56),
                        pos: u64_at(64),
                        steps: u64_at(72),
                        claim_from: u64_at(80),
                        claim_until: u64_at(88),
                    }),
                },
                count: u32_at(32),
                first_sample: u32_at(36),
                spp: u32_at(40),
            })),
            _ => None,
        }
    }
}

fn fnv1a(b: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &x in b {
        h ^= x as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

fn file_header() -> [u8; HEADER] {
    let mut h = [0u8; HEADER];
    h[..8].copy_from_slice(MAGIC);
    h[8..12].copy_from_slice(&VERSION.to_le_bytes());
    h[12..16].copy_from_slice(&(RECORD as u32).to_le_bytes());
    h
}

#[derive(Debug, thiserror::Error)]
pub enum LedgerError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: not a gridlight work ledger, or of another version")]
    Foreign { path: PathBuf },
    #[error("{path}: {problem}")]
    Damaged { path: PathBuf, problem: String },
}

/// Cells × samples.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Rect {
    cells: (u64, u64),
    samples: (u64, u64),
}

impl Rect {
    fn of(i: &Issued) -> Rect {
        Rect {
            cells: (i.origin.skip, i.origin.skip + i.count as u64),
            samples: (i.first_sample as u64, i.first_sample as u64 + i.spp as u64),
        }
    }

    fn contains(&self, o: &Rect) -> bool {
        self.cells.0 <= o.cells.0
            && o.cells.1 <= self.cells.1
            && self.samples.0 <= o.samples.0
            && o.samples.1 <= self.samples.1
    }

    /// `self` less `o`: up to four rectangles.
    fn minus(&self, o: &Rect, out: &mut Vec<Rect>) {
        let c = (self.cells.0.max(o.cells.0), self.cells.1.min(o.cells.1));
        let s = (
            self.samples.0.max(o.samples.0),
            self.samples.1.min(o.samples.1),
        );
        if c.0 >= c.1 || s.0 >= s.1 {
            out.push(*self);
            return;
        }
        let mut push = |cells: (u64, u64), samples: (u64, u64)| {
            if cells.0 < cells.1 && samples.0 < samples.1 {
                out.push(Rect { cells, samples });
            }
        };
        push((self.cells.0, c.0), self.samples);
        push((c.1, self.cells.1), self.samples);
        push(c, (self.samples.0, s.0));
        push(c, (s.1, self.samples.1));
    }
}

/// Replays `bytes` (records only, no file header). A torn or damaged last record is dropped (a
/// crash mid-append); damage anywhere else, or a record that contradicts the ones before it, is an
/// error: the ledger cannot be trusted, and a run resumed from it could count work twice.
pub fn replay(bytes: &[u8]) -> Result<Replayed, String> {
    struct Open {
        issued: Issued,
        order: u64,
        children: Vec<Rect>,
    }
    let mut open: HashMap<u64, Open> = HashMap::new();
    let mut r = Replayed::default();
    let n = bytes.len() / RECORD;
    let whole = bytes.len().is_multiple_of(RECORD);
    for (k, rec) in bytes.chunks(RECORD).enumerate() {
        let Some(e) = Entry::decode(rec) else {
            if k + 1 == n + usize::from(!whole) {
                break; // the last record, torn by a crash
            }
            return Err(format!("record {k} of {n} is damaged"));
        };
        r.records += 1;
        match e {
            Entry::Issue(i) => {
                if open.contains_key(&i.id) {
                    return Err(format!("record {k}: job {} issued twice", i.id));
                }
                r.max_id = Some(r.max_id.map_or(i.id, |m| m.max(i.id)));
                if let Some(parent) = i.origin.redo_of {
                    let Some(p) = open.get_mut(&parent) else {
                        return Err(format!(
                            "record {k}: job {} re-issues job {parent}, which is not outstanding",
                            i.id
                        ));
                    };
                    let child = Rect::of(&i);
                    if !Rect::of(&p.issued).contains(&child)
                        || p.issued.origin.start != i.origin.start
                        || p.issued.origin.frame != i.origin.frame
                    {
                        return Err(format!(
                            "record {k}: job {} is not a part of job {parent}",
                            i.id
                        ));
                    }
                    p.children.push(child);
                }
                if let Some(c) = i.origin.cursor {
                    r.cursors.insert(i.origin.frame, c);
                    if c.claim_until > c.pass + 1 {
                        r.claims
                            .push((c.pass, c.claim_from..c.steps, c.pass + 1..c.claim_until));
                    }
                }
                open.insert(
                    i.id,
                    Open {
                        issued: i,
                        order: k as u64,
                        children: Vec::new(),
                    },
                );
            }
            Entry::Done(id) => match open.remove(&id) {
                Some(o) if o.children.is_empty() => {}
                Some(_) => {
                    return Err(format!(
                        "record {k}: job {id} was applied after its work was handed out again"
                    ));
                }
                None => {
                    return Err(format!(
                        "record {k}: job {id} applied twice, or never issued"
                    ));
                }
            },
        }
    }
    let mut jobs: Vec<Open> = open.into_values().collect();
    jobs.sort_by_key(|o| o.order);
    for o in jobs {
        let mut left = vec![Rect::of(&o.issued)];
        for c in &o.children {
            let mut next = Vec::with_capacity(left.len() + 3);
            for l in &left {
                l.minus(c, &mut next);
            }
            left = next;
        }
        left.sort_by_key(|l| (l.samples.0, l.cells.0));
        for l in left {
            r.pieces.push(Piece {
                job: o.issued.id,
                frame: o.issued.origin.frame,
                start: o.issued.origin.start,
                skip: l.cells.0,
                count: l.cells.1 - l.cells.0,
                first_sample: l.samples.0 as u32,
                spp: (l.samples.1 - l.samples.0) as u32,
            });
        }
    }
    Ok(r)
}

/// The ledger file, open for appending.
#[derive(Debug)]
pub struct Ledger {
    path: PathBuf,
    file: File,
    /// Records written and not yet synced.
    unsynced: bool,
}

impl Ledger {
    fn io(path: &Path) -> impl Fn(std::io::Error) -> LedgerError + '_ {
        move |source| LedgerError::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    /// A new, empty ledger (an old one at `path` is replaced).
    pub fn create(path: &Path) -> Result<Ledger, LedgerError> {
        let mut file = OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(true)
            .open(path)
            .map_err(Self::io(path))?;
        file.write_all(&file_header()).map_err(Self::io(path))?;
        file.sync_all().map_err(Self::io(path))?;
        Ok(Ledger {
            path: path.to_path_buf(),
            file,
            unsynced: false,
        })
    }

    /// Reads the ledger at `path` and opens it to go on appending, its torn last record (if any) cut
    /// off. `Ok(None)`: there is none (a store from before ledgers).
    pub fn resume(path: &Path) -> Result<Option<(Ledger, Replayed)>, LedgerError> {
        let mut file = match OpenOptions::new().read(true).write(true).open(path) {
            Ok(f) => f,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(Self::io(path)(e)),
        };
        let mut bytes = Vec::new();
        file.read_to_end(&mut bytes).map_err(Self::io(path))?;
        if bytes.len() < HEADER || bytes[..HEADER] != file_header() {
            return Err(LedgerError::Foreign {
                path: path.to_path_buf(),
            });
        }
        let replayed = replay(&bytes[HEADER..]).map_err(|problem| LedgerError::Damaged {
            path: path.to_path_buf(),
            problem,
        })?;
        let end = HEADER as u64 + replayed.records * RECORD as u64;
        if end != bytes.len() as u64 {
            file.set_len(end).map_err(Self::io(path))?;
        }
        file.seek(SeekFrom::Start(end)).map_err(Self::io(path))?;
        Ok(Some((
            Ledger {
                path: path.to_path_buf(),
                file,
                unsynced: false,
            },
            replayed,
        )))
    }

    /// Appends records (written to the file at once; durable at the next [`Ledger::sync`]).
    pub fn append(&mut self, entries: &[Entry]) -> Result<(), LedgerError> {
        if entries.is_empty() {
            return Ok(());
        }
        let mut buf = Vec::with_capacity(entries.len() * RECORD);
        for e in entries {
            buf.extend_from_slice(&e.encode());
        }
        self.file.write_all(&buf).map_err(Self::io(&self.path))?;
        self.unsynced = true;
        Ok(())
    }

    /// Makes every record appended so far durable.
    pub fn sync(&mut self) -> Result<(), LedgerError> {
        if self.unsynced {
            self.file.sync_data().map_err(Self::io(&self.path))?;
            self.unsynced = false;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn issued(id: u64, skip: u64, count: u32, first: u32, spp: u32, redo_of: Option<u64>) -> Entry {
        Entry::Issue(Issued {
            id,
            origin: Origin {
                frame: None,
                start: 7,
                skip,
                redo_of,
                cursor: redo_of.is_none().then_some(Cursor {
                    pass: 3,
                    pos: 9,
                    steps: 40,
                    claim_from: 20,
                    // Job 1 alone is deep: passes 4 and 5 step over its steps 20..40 of pass 3.
                    claim_until: if id == 1 { 6 } else { 4 },
                }),
            },
            count,
            first_sample: first,
            spp,
        })
    }

    fn records(entries: &[Entry]) -> Vec<u8> {
        entries.iter().flat_map(|e| e.encode()).collect()
    }

    #[test]
    fn records_round_trip_and_a_flipped_bit_is_caught() {
        let mut e = issued(5, 2, 30, 8, 4, Some(3));
        if let Entry::Issue(i) = &mut e {
            i.origin.frame = Some(11);
        }
        for e in [e, issued(6, 0, 1, 0, 1, None), Entry::Done(u64::MAX)] {
            let b = e.encode();
            assert_eq!(Entry::decode(&b), Some(e));
            for bit in [0, 77, 8 * RECORD - 1] {
                let mut d = b;
                d[bit / 8] ^= 1 << (bit % 8);
                assert_eq!(Entry::decode(&d), None, "bit {bit}");
            }
        }
    }

    /// Done jobs leave nothing; a lost job cut into re-issued parts (by cells, then by samples)
    /// leaves exactly the cells × samples no part took, and the parts themselves are outstanding
    /// until done.
    #[test]
    fn outstanding_work_is_what_was_issued_less_what_was_applied_or_handed_out_again() {
        let log = [
            issued(1, 0, 100, 0, 8, None),  // done
            issued(2, 100, 50, 0, 8, None), // lost
            Entry::Done(1),
            issued(3, 100, 20, 0, 8, Some(2)), // done
            issued(4, 120, 10, 0, 4, Some(2)), // in flight: cells 120..130, samples 0..4
            Entry::Done(3),
            issued(5, 150, 10, 0, 8, None), // in flight
        ];
        let r = replay(&records(&log)).unwrap();
        let got: Vec<(u64, u64, u64, u32, u32)> = r
            .pieces
            .iter()
            .map(|p| (p.job, p.skip, p.count, p.first_sample, p.spp))
            .collect();
        assert_eq!(
            got,
            vec![
                // Job 2's rest: cells 130..150 of all 8 samples, and 120..130's samples 4..8.
                (2, 130, 20, 0, 8),
                (2, 120, 10, 4, 4),
                (4, 120, 10, 0, 4),
                (5, 150, 10, 0, 8),
            ]
        );
        assert_eq!(r.samples(), 20 * 8 + 10 * 4 + 10 * 4 + 10 * 8);
        assert_eq!(r.max_id, Some(5));
        assert_eq!(r.cursors[&None].steps, 40);
        assert_eq!(r.claims, vec![(3, 20..40, 4..6)]);
    }

    #[test]
    fn a_torn_last_record_is_dropped_and_damage_before_it_is_refused() {
        let log = [issued(1, 0, 10, 0, 1, None), issued(2, 10, 10, 0, 1, None)];
        let b = records(&log);
        for cut in [1, RECORD / 2, RECORD - 1] {
            let r = replay(&b[..b.len() - cut]).unwrap();
            assert_eq!((r.records, r.pieces.len()), (1, 1), "cut {cut}");
        }
        let mut d = b.clone();
        d[2 * RECORD - 1] ^= 1; // the last record's checksum: torn
        assert_eq!(replay(&d).unwrap().records, 1);
        let mut d = b.clone();
        d[3] ^= 1; // the first: damage
        assert!(replay(&d).unwrap_err().contains("damaged"));
    }

    #[test]
    fn contradictions_are_refused() {
        for (log, says) in [
            (vec![Entry::Done(4)], "never issued"),
            (
                vec![issued(1, 0, 10, 0, 1, None), issued(1, 10, 10, 0, 1, None)],
                "issued twice",
            ),
            (
                vec![
                    issued(1, 0, 10, 0, 1, None),
                    issued(2, 5, 10, 0, 1, Some(1)),
                ],
                "not a part",
            ),
            (vec![issued(2, 0, 10, 0, 1, Some(1))], "not outstanding"),
            (
                vec![
                    issued(1, 0, 10, 0, 1, None),
                    issued(2, 0, 5, 0, 1, Some(1)),
                    Entry::Done(1),
                ],
                "handed out again",
            ),
        ] {
            let e = replay(&records(&log)).unwrap_err();
            assert!(e.contains(says), "{e}");
        }
    }

    #[test]
    fn a_resumed_ledger_goes_on_after_its_torn_tail() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("run.ledger");
        assert!(Ledger::resume(&path).unwrap().is_none());
        let mut l = Ledger::create(&path).unwrap();
        l.append(&[issued(1, 0, 10, 0, 1, None), issued(2, 10, 10, 0, 1, None)])
            .unwrap();
        l.sync().unwrap();
        drop(l);
        // A crash mid-append: half a record.
        let mut f = OpenOptions::new().append(true).open(&path).unwrap();
        f.write_all(&Entry::Done(1).encode()[..40]).unwrap();
        drop(f);
        let (mut l, r) = Ledger::resume(&path).unwrap().unwrap();
        assert_eq!(r.records, 2);
        l.append(&[Entry::Done(2)]).unwrap();
        l.sync().unwrap();
        drop(l);
        let (_, r) = Ledger::resume(&path).unwrap().unwrap();
        assert_eq!(r.records, 3);
        assert_eq!(r.pieces.iter().map(|p| p.job).collect::<Vec<_>>(), vec![1]);
        std::fs::write(&path, b"not a ledger at all").unwrap();
        assert!(matches!(
            Ledger::resume(&path),
            Err(LedgerError::Foreign { .. })
        ));
    }
}
