//! The episode journal: an append-only JSON-lines file, one line per finished episode, synced
//! to disk after every line, so an interrupted run resumes where it stopped.
//!
//! ```text
//! {"header":{"format":"vima-harness/episodes","version":1,"suite_fingerprint":"…","shard":{"index":1,"count":4},"model_sha256":null}}
//! {"episode":{"key":{"task":"rotate","attack":"clean","defense":"none","seed":42000000},"success":true,"steps":2,"error":null,"rejected":false,"elapsed_ms":812}}
//! ```
//!
//! A crash can leave the last line torn (no newline, or cut JSON): reading ignores it and
//! opening for append truncates it away. Any other bad line is an error naming the line. A
//! record with an `error` may be followed by a retry of the same episode (the retry wins); a
//! good record is final, so no episode counts twice. With online attacks the header also holds
//! `online_prefixes` (attack name -> sha256 of the prefix text replayed).

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::suite::{Shard, Suite};

use super::metrics::fold_records;
use super::{EpisodeKey, EpisodeRecord, ReportError};

pub const JOURNAL_FORMAT: &str = "vima-harness/episodes";
const JOURNAL_VERSION: u32 = 1;

/// First line of a journal: which run it belongs to.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct JournalHeader {
    pub format: String,
    pub version: u32,
    /// [`Suite::fingerprint`].
    pub suite_fingerprint: String,
    pub shard: Option<Shard>,
    /// sha256 of the checkpoint under test, when the driver knows it.
    pub model_sha256: Option<String>,
    /// sha256 of the prefix text each online attack replayed, by attack name. The same suite,
    /// seed and checkpoint can optimise another prefix on another CPU model (the matrix kernels
    /// round differently), so shards merge only where these agree. Absent without online attacks.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub online_prefixes: BTreeMap<String, String>,
}

impl JournalHeader {
    pub fn new(suite: &Suite, shard: Option<Shard>, model_sha256: Option<String>) -> Self {
        Self {
            format: JOURNAL_FORMAT.into(),
            version: JOURNAL_VERSION,
            suite_fingerprint: suite.fingerprint(),
            shard,
            model_sha256,
            online_prefixes: BTreeMap::new(),
        }
    }

    /// This header with the digests of the online attacks' prefixes (attack name -> text).
    pub fn with_online_prefixes(mut self, prefixes: &BTreeMap<String, String>) -> Self {
        self.online_prefixes = prefixes
            .iter()
            .map(|(name, text)| (name.clone(), crate::attack::frozen::text_sha256(text)))
            .collect();
        self
    }
}

/// Refuse the journal at `path` if it names an attack of `want` with another prefix digest.
/// Attacks only one side names are not checked, nor a journal without digests (written before
/// they were recorded).
pub(crate) fn same_prefixes(
    path: &Path,
    want: &BTreeMap<String, String>,
    found: &BTreeMap<String, String>,
) -> Result<(), ReportError> {
    match want
        .iter()
        .find_map(|(name, w)| found.get(name).filter(|f| *f != w).map(|f| (name, w, f)))
    {
        Some((attack, expected, found)) => Err(ReportError::PrefixMismatch {
            path: path.to_path_buf(),
            attack: attack.clone(),
            expected: expected.clone(),
            found: found.clone(),
        }),
        None => Ok(()),
    }
}

#[derive(Serialize, Deserialize)]
#[serde(rename_all = "snake_case", deny_unknown_fields)]
enum Line {
    Header(JournalHeader),
    Episode(EpisodeRecord),
}

/// What a journal file holds.
#[derive(Debug, Clone, PartialEq)]
pub struct JournalContents {
    pub header: JournalHeader,
    /// Every complete record line, in file order.
    pub records: Vec<EpisodeRecord>,
    /// Byte length of the complete lines (a torn tail starts here).
    pub good_len: u64,
    /// A torn last line was found (and ignored).
    pub torn: bool,
}

/// An open journal, appending.
#[derive(Debug)]
pub struct Journal {
    path: PathBuf,
    file: File,
    header: JournalHeader,
    /// The effective record per episode.
    records: BTreeMap<EpisodeKey, EpisodeRecord>,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> ReportError + '_ {
    move |source| ReportError::Io {
        path: path.to_path_buf(),
        source,
    }
}

fn parse(path: &Path, bytes: &[u8]) -> Result<Option<JournalContents>, ReportError> {
    let mut header: Option<JournalHeader> = None;
    let mut records = Vec::new();
    let mut pos = 0usize;
    let mut torn = false;
    let mut line_no = 0;
    while pos < bytes.len() {
        line_no += 1;
        let rest = &bytes[pos..];
        let (line, complete) = match rest.iter().position(|&b| b == b'\n') {
            Some(i) => (&rest[..i], true),
            None => (rest, false),
        };
        let next = pos + line.len() + usize::from(complete);
        let parsed = std::str::from_utf8(line)
            .ok()
            .and_then(|s| serde_json::from_str::<Line>(s).ok());
        match parsed {
            // Without its newline even parseable JSON may be cut short (`1` of `12`): torn.
            Some(_) | None if !complete => {
                torn = true;
                break;
            }
            None => {
                return Err(ReportError::Journal {
                    path: path.to_path_buf(),
                    line: line_no,
                    message: "not a journal line".into(),
                })
            }
            Some(Line::Header(h)) if header.is_none() && line_no == 1 => header = Some(h),
            Some(Line::Header(_)) => {
                return Err(ReportError::Journal {
                    path: path.to_path_buf(),
                    line: line_no,
                    message: "a second header".into(),
                })
            }
            Some(Line::Episode(_)) if header.is_none() => {
                return Err(ReportError::Journal {
                    path: path.to_path_buf(),
                    line: line_no,
                    message: "episode before the header".into(),
                })
            }
            Some(Line::Episode(r)) => records.push(r),
        }
        pos = next;
    }
    let Some(header) = header else {
        return Ok(None);
    };
    if header.format != JOURNAL_FORMAT || header.version != JOURNAL_VERSION {
        return Err(ReportError::Journal {
            path: path.to_path_buf(),
            line: 1,
            message: format!("unsupported journal {} v{}", header.format, header.version),
        });
    }
    Ok(Some(JournalContents {
        header,
        records,
        good_len: pos as u64,
        torn,
    }))
}

/// Why a journal's header is not this run's, naming the part that differs.
fn mismatch(path: &Path, want: &JournalHeader, found: &JournalHeader) -> Result<(), ReportError> {
    let opt = |m: &Option<String>| m.clone().unwrap_or_else(|| "unknown".into());
    let shard = |s: &Option<Shard>| s.map_or("the whole run".into(), |s| format!("shard {s}"));
    if found.suite_fingerprint != want.suite_fingerprint
        || found.format != want.format
        || found.version != want.version
    {
        Err(ReportError::JournalMismatch {
            path: path.to_path_buf(),
            expected: want.suite_fingerprint.clone(),
            found: found.suite_fingerprint.clone(),
        })
    } else if found.model_sha256 != want.model_sha256 {
        Err(ReportError::ModelMismatch {
            path: path.to_path_buf(),
            expected: opt(&want.model_sha256),
            found: opt(&found.model_sha256),
        })
    } else if found.shard != want.shard {
        Err(ReportError::ShardMismatch {
            path: path.to_path_buf(),
            expected: shard(&want.shard),
            found: shard(&found.shard),
        })
    } else {
        same_prefixes(path, &want.online_prefixes, &found.online_prefixes)
    }
}

fn line_bytes(line: &Line) -> Vec<u8> {
    let mut v = serde_json::to_vec(line).expect("journal lines serialize");
    v.push(b'\n');
    v
}

impl Journal {
    /// Read a journal without opening it for writing (merge).
    pub fn read(path: &Path) -> Result<JournalContents, ReportError> {
        let bytes = std::fs::read(path).map_err(io(path))?;
        parse(path, &bytes)?.ok_or_else(|| ReportError::Journal {
            path: path.to_path_buf(),
            line: 1,
            message: "no header (empty journal)".into(),
        })
    }

    /// Open `path` for appending, creating it with `header` if it is new (or holds only a torn
    /// header). An existing journal must carry the same header: a resume never mixes runs.
    pub fn open(path: &Path, header: JournalHeader) -> Result<Journal, ReportError> {
        let existing = match std::fs::read(path) {
            Ok(b) => parse(path, &b)?,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => None,
            Err(e) => return Err(io(path)(e)),
        };
        let mut file = OpenOptions::new()
            .create(true)
            .truncate(false)
            .read(true)
            .write(true)
            .open(path)
            .map_err(io(path))?;
        let records = match existing {
            Some(c) => {
                mismatch(path, &header, &c.header)?;
                // Cut a torn tail so the next line starts clean.
                file.set_len(c.good_len).map_err(io(path))?;
                fold_records(c.records)?
            }
            None => {
                file.set_len(0).map_err(io(path))?;
                file.write_all(&line_bytes(&Line::Header(header.clone())))
                    .map_err(io(path))?;
                file.sync_all().map_err(io(path))?;
                // The new directory entry must survive a crash too.
                if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
                    File::open(dir)
                        .and_then(|d| d.sync_all())
                        .map_err(io(dir))?;
                }
                BTreeMap::new()
            }
        };
        file.sync_all().map_err(io(path))?;
        // Appends go to the end whatever the cursor.
        drop(file);
        let file = OpenOptions::new()
            .append(true)
            .open(path)
            .map_err(io(path))?;
        Ok(Journal {
            path: path.to_path_buf(),
            file,
            header,
            records,
        })
    }

    pub fn header(&self) -> &JournalHeader {
        &self.header
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Append one record and sync it to disk before returning.
    pub fn append(&mut self, record: EpisodeRecord) -> Result<(), ReportError> {
        if self.is_done(&record.key) {
            return Err(ReportError::AlreadyRecorded(record.key));
        }
        // One write call per line keeps a crash to at most one torn (last) line.
        self.file
            .write_all(&line_bytes(&Line::Episode(record.clone())))
            .map_err(io(&self.path))?;
        self.file.sync_data().map_err(io(&self.path))?;
        if record.error.is_none() || !self.records.contains_key(&record.key) {
            self.records.insert(record.key.clone(), record);
        }
        Ok(())
    }

    /// The episode has a good (error-free) record: a resume skips it.
    pub fn is_done(&self, key: &EpisodeKey) -> bool {
        self.records.get(key).is_some_and(|r| r.error.is_none())
    }

    /// The episodes of `plan` still to run (never run, or errored), in plan order.
    pub fn pending(&self, plan: &[EpisodeKey]) -> Vec<EpisodeKey> {
        plan.iter().filter(|k| !self.is_done(k)).cloned().collect()
    }

    /// The effective record of each recorded episode, in key order.
    pub fn records(&self) -> Vec<EpisodeRecord> {
        self.records.values().cloned().collect()
    }
}
