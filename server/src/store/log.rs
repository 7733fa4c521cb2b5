//! An append-only record log: a 16-byte file header, then records of
//! `[payload length: u32 LE][crc32 of length and payload: u32 LE][payload]`.
//!
//! Hand-written because what it needs is small and exact (a record is acknowledged only after
//! it is on disk; a torn or corrupt tail is found, cut off and reported, and everything before
//! it is kept), while the embedded stores on crates.io bring their own compaction, threads and
//! file layout to replace a file we only ever append to and read once, at start.
//!
//! Appends go to a user-space buffer; [`LogWriter::flush`] hands them to the OS (enough to
//! survive a crash of the process) and [`LogWriter::sync`] also fsyncs (enough to survive a
//! crash of the machine).

use std::fs::{File, OpenOptions};
use std::io::{self, BufReader, Read, Seek, SeekFrom, Write};
use std::path::Path;

/// Identifies the file and its format version (the last byte).
pub const MAGIC: [u8; 8] = *b"GPMPCLG\x01";
const HEADER_LEN: u64 = 16;
const RECORD_HEADER: usize = 8;
/// Longer records are refused on write and taken as corruption on read (a corrupt length
/// field must not make the reader allocate gigabytes).
pub const MAX_RECORD: usize = 16 << 20;
/// Buffered bytes past which an append writes them to the OS before returning.
const FLUSH_AT: usize = 64 << 10;

fn checksum(len: [u8; 4], payload: &[u8]) -> u32 {
    let mut h = crc32fast::Hasher::new();
    h.update(&len);
    h.update(payload);
    h.finalize()
}

/// What recovery cut off the end of a log.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TornTail {
    /// Byte offset of the first record that could not be read (the file's new length).
    pub offset: u64,
    /// Bytes removed from there to the old end of the file.
    pub dropped_bytes: u64,
    /// Why the record at `offset` was not kept.
    pub reason: String,
}

impl std::fmt::Display for TornTail {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} bytes at offset {} truncated ({})", self.dropped_bytes, self.offset, self.reason)
    }
}

#[derive(Debug, thiserror::Error)]
pub enum LogError {
    #[error("{0}")]
    Io(#[from] io::Error),
    #[error("not a gpmpc log (file header {0:02x?})")]
    NotALog(Vec<u8>),
    #[error("record of {0} bytes exceeds the limit of {MAX_RECORD}")]
    TooLarge(usize),
    #[error("an earlier write failed ({0}); the log accepts nothing more until the server restarts")]
    Poisoned(String),
}

pub struct LogWriter {
    file: File,
    buf: Vec<u8>,
    records: u64,
    /// Set after a failed write: what reached the file is then unknown, so nothing more is
    /// appended behind it (recovery at the next start cuts any partial record).
    poisoned: Option<String>,
}

/// Opened log: its writer, positioned after the last good record, and what recovery found.
pub struct Opened {
    pub writer: LogWriter,
    pub records: u64,
    pub torn: Option<TornTail>,
}

impl LogWriter {
    /// Creates a new, empty log (fails if the file exists) and makes its header durable.
    pub fn create(path: &Path) -> io::Result<LogWriter> {
        let mut file = OpenOptions::new().read(true).write(true).create_new(true).open(path)?;
        let mut header = [0u8; HEADER_LEN as usize];
        header[..8].copy_from_slice(&MAGIC);
        file.write_all(&header)?;
        file.sync_all()?;
        Ok(LogWriter { file, buf: Vec::new(), records: 0, poisoned: None })
    }

    /// Opens an existing log, calls `visit` on each good record's payload in order, cuts off
    /// a torn or corrupt tail (and fsyncs the cut), and returns the writer for appending.
    ///
    /// `visit` may refuse a record (a payload that passed its checksum but does not decode):
    /// it is treated like a corrupt one, and it and everything after it are cut.
    pub fn open(path: &Path, mut visit: impl FnMut(&[u8]) -> Result<(), String>) -> Result<Opened, LogError> {
        let mut file = OpenOptions::new().read(true).write(true).open(path)?;
        let file_len = file.metadata()?.len();
        let mut reader = BufReader::with_capacity(1 << 20, &mut file);
        let mut header = [0u8; HEADER_LEN as usize];
        let got = read_up_to(&mut reader, &mut header)?;
        if got < HEADER_LEN as usize {
            // The header itself is torn (a crash right at creation, before anything was
            // acknowledged): start over with an empty log.
            if header[..got.min(8)] != MAGIC[..got.min(8)] {
                return Err(LogError::NotALog(header[..got].to_vec()));
            }
            drop(reader);
            file.set_len(0)?;
            file.seek(SeekFrom::Start(0))?;
            let mut fresh = [0u8; HEADER_LEN as usize];
            fresh[..8].copy_from_slice(&MAGIC);
            file.write_all(&fresh)?;
            file.sync_all()?;
            let torn = (got > 0 || file_len > 0).then(|| TornTail { offset: 0, dropped_bytes: file_len, reason: "torn file header".into() });
            return Ok(Opened { writer: LogWriter { file, buf: Vec::new(), records: 0, poisoned: None }, records: 0, torn });
        }
        if header[..8] != MAGIC {
            return Err(LogError::NotALog(header[..8].to_vec()));
        }

        let mut offset = HEADER_LEN;
        let mut records = 0u64;
        let mut payload = Vec::new();
        let torn_reason = loop {
            let mut rh = [0u8; RECORD_HEADER];
            let got = read_up_to(&mut reader, &mut rh)?;
            if got == 0 {
                break None;
            }
            if got < RECORD_HEADER {
                break Some(format!("record header cut after {got} of {RECORD_HEADER} bytes"));
            }
            let len_bytes: [u8; 4] = rh[..4].try_into().expect("4 bytes");
            let len = u32::from_le_bytes(len_bytes) as usize;
            let crc = u32::from_le_bytes(rh[4..].try_into().expect("4 bytes"));
            if len > MAX_RECORD {
                break Some(format!("record length {len} exceeds the limit of {MAX_RECORD}"));
            }
            payload.resize(len, 0);
            let got = read_up_to(&mut reader, &mut payload)?;
            if got < len {
                break Some(format!("record cut after {got} of {len} payload bytes"));
            }
            if checksum(len_bytes, &payload) != crc {
                break Some("checksum mismatch".to_string());
            }
            if let Err(why) = visit(&payload) {
                break Some(format!("record {records} does not decode: {why}"));
            }
            offset += (RECORD_HEADER + len) as u64;
            records += 1;
        };
        drop(reader);
        let torn = match torn_reason {
            Some(reason) => {
                file.set_len(offset)?;
                file.sync_all()?;
                Some(TornTail { offset, dropped_bytes: file_len - offset, reason })
            }
            None => None,
        };
        file.seek(SeekFrom::Start(offset))?;
        Ok(Opened { writer: LogWriter { file, buf: Vec::new(), records, poisoned: None }, records, torn })
    }

    /// Records appended or recovered so far.
    pub fn records(&self) -> u64 {
        self.records
    }

    /// Appends one record to the buffer (writing the buffer to the OS when it is large).
    pub fn append(&mut self, payload: &[u8]) -> Result<(), LogError> {
        if let Some(why) = &self.poisoned {
            return Err(LogError::Poisoned(why.clone()));
        }
        if payload.len() > MAX_RECORD {
            return Err(LogError::TooLarge(payload.len()));
        }
        let len = (payload.len() as u32).to_le_bytes();
        self.buf.extend_from_slice(&len);
        self.buf.extend_from_slice(&checksum(len, payload).to_le_bytes());
        self.buf.extend_from_slice(payload);
        self.records += 1;
        if self.buf.len() >= FLUSH_AT {
            self.flush()?;
        }
        Ok(())
    }

    /// Writes the buffered records to the OS: they survive a crash of this process.
    pub fn flush(&mut self) -> Result<(), LogError> {
        if let Some(why) = &self.poisoned {
            return Err(LogError::Poisoned(why.clone()));
        }
        if self.buf.is_empty() {
            return Ok(());
        }
        match self.file.write_all(&self.buf) {
            Ok(()) => {
                self.buf.clear();
                Ok(())
            }
            Err(e) => {
                self.poisoned = Some(e.to_string());
                Err(e.into())
            }
        }
    }

    /// A second handle on the file, to fsync without holding whatever guards the writer
    /// (appends may go on meanwhile; the fsync still covers everything flushed before it).
    pub fn sync_handle(&self) -> Result<File, LogError> {
        if let Some(why) = &self.poisoned {
            return Err(LogError::Poisoned(why.clone()));
        }
        Ok(self.file.try_clone()?)
    }

    /// Refuses every later append (after an fsync through [`Self::sync_handle`] failed).
    pub fn poison(&mut self, why: String) {
        self.poisoned.get_or_insert(why);
    }

    /// Flushes and fsyncs: every record appended so far survives a crash of the machine.
    pub fn sync(&mut self) -> Result<(), LogError> {
        self.flush()?;
        if let Err(e) = self.file.sync_data() {
            // After a failed fsync the kernel may have dropped the dirty pages: what is on
            // disk is unknown, so stop appending.
            self.poisoned = Some(e.to_string());
            return Err(e.into());
        }
        Ok(())
    }
}

/// Reads until `buf` is full or the end of the input; returns the bytes read.
fn read_up_to(r: &mut impl Read, buf: &mut [u8]) -> io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn temp(label: &str) -> std::path::PathBuf {
        let dir = std::env::temp_dir().join(format!("gpmpc-log-{label}-{}-{:?}", std::process::id(), std::thread::current().id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir.join("t.log")
    }

    fn payload(i: usize) -> Vec<u8> {
        (0..(i * 7) % 50 + 1).map(|k| (i * 31 + k) as u8).collect()
    }

    fn read_all(path: &Path) -> (Vec<Vec<u8>>, Option<TornTail>) {
        let mut got = Vec::new();
        let opened = LogWriter::open(path, |p| {
            got.push(p.to_vec());
            Ok(())
        })
        .unwrap();
        assert_eq!(opened.records as usize, got.len());
        (got, opened.torn)
    }

    fn write_n(path: &Path, n: usize) {
        let mut w = LogWriter::create(path).unwrap();
        for i in 0..n {
            w.append(&payload(i)).unwrap();
        }
        w.sync().unwrap();
    }

    #[test]
    fn round_trip_and_appending_after_reopen() {
        let path = temp("round");
        write_n(&path, 100);
        let (got, torn) = read_all(&path);
        assert_eq!(torn, None);
        assert_eq!(got, (0..100).map(payload).collect::<Vec<_>>());
        let mut w = LogWriter::open(&path, |_| Ok(())).unwrap().writer;
        assert_eq!(w.records(), 100);
        w.append(b"more").unwrap();
        w.sync().unwrap();
        let (got, torn) = read_all(&path);
        assert_eq!((got.len(), got.last().unwrap().as_slice(), torn), (101, &b"more"[..], None));
        // An empty payload is a valid record.
        let path = temp("empty");
        let mut w = LogWriter::create(&path).unwrap();
        w.append(b"").unwrap();
        w.flush().unwrap();
        assert_eq!(read_all(&path).0, vec![Vec::<u8>::new()]);
    }

    #[test]
    fn a_torn_tail_is_cut_at_every_length_and_the_good_records_kept() {
        let path = temp("torn");
        write_n(&path, 10);
        let full = std::fs::read(&path).unwrap();
        let last_len = RECORD_HEADER + payload(9).len();
        let good = full.len() - last_len;
        // Every cut inside the last record: header cut, payload cut.
        for cut in 1..last_len {
            std::fs::write(&path, &full[..full.len() - cut]).unwrap();
            let (got, torn) = read_all(&path);
            assert_eq!(got.len(), 9, "cut {cut}");
            let torn = torn.expect("torn tail reported");
            assert_eq!((torn.offset, torn.dropped_bytes), (good as u64, (last_len - cut) as u64), "cut {cut}");
            assert_eq!(std::fs::metadata(&path).unwrap().len(), good as u64, "the file is truncated to its good records");
            // A second open finds a clean log.
            assert_eq!(read_all(&path), ((0..9).map(payload).collect(), None));
        }
    }

    #[test]
    fn a_bad_checksum_or_length_ends_the_log_there() {
        let path = temp("crc");
        write_n(&path, 10);
        let full = std::fs::read(&path).unwrap();
        let rec = |i: usize| RECORD_HEADER + payload(i).len();
        let start_of_5 = HEADER_LEN as usize + (0..5).map(rec).sum::<usize>();
        // A flipped payload byte of record 5.
        let mut bad = full.clone();
        bad[start_of_5 + RECORD_HEADER] ^= 0x40;
        std::fs::write(&path, &bad).unwrap();
        let (got, torn) = read_all(&path);
        assert_eq!(got, (0..5).map(payload).collect::<Vec<_>>());
        let torn = torn.unwrap();
        assert_eq!((torn.offset as usize, torn.reason.as_str()), (start_of_5, "checksum mismatch"));
        assert_eq!(torn.dropped_bytes as usize, full.len() - start_of_5);
        // A length field changed to a smaller value fails the checksum too.
        let mut bad = full.clone();
        bad[start_of_5] = bad[start_of_5].wrapping_sub(1);
        std::fs::write(&path, &bad).unwrap();
        assert_eq!(read_all(&path).0.len(), 5);
        // An absurd length is not allocated.
        let mut bad = full.clone();
        bad[start_of_5..start_of_5 + 4].copy_from_slice(&u32::MAX.to_le_bytes());
        std::fs::write(&path, &bad).unwrap();
        let (got, torn) = read_all(&path);
        assert_eq!(got.len(), 5);
        assert!(torn.unwrap().reason.contains("exceeds the limit"));
    }

    #[test]
    fn a_record_the_visitor_refuses_ends_the_log_there() {
        let path = temp("visit");
        write_n(&path, 6);
        let opened = LogWriter::open(&path, |p| if p == payload(3) { Err("wrong size".into()) } else { Ok(()) }).unwrap();
        assert_eq!(opened.records, 3);
        assert!(opened.torn.unwrap().reason.contains("wrong size"));
    }

    #[test]
    fn headers_torn_foreign_or_missing() {
        let path = temp("header");
        std::fs::write(&path, &MAGIC[..5]).unwrap();
        let opened = LogWriter::open(&path, |_| Ok(())).unwrap();
        assert_eq!((opened.records, opened.torn.unwrap().reason.as_str()), (0, "torn file header"));
        assert_eq!(read_all(&path), (vec![], None));
        std::fs::write(&path, b"something else entirely").unwrap();
        assert!(matches!(LogWriter::open(&path, |_| Ok(())), Err(LogError::NotALog(_))));
        assert!(LogWriter::create(&path).is_err(), "create never overwrites");
        let mut w = LogWriter::create(&path.with_extension("new")).unwrap();
        assert!(matches!(w.append(&vec![0u8; MAX_RECORD + 1]), Err(LogError::TooLarge(_))));
    }
}
