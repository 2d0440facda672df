//! The database file: checks before anything is written, the schema
//! migrations (`migrations/000N.sql`), WAL, and the connections kept open
//! between requests.

use std::collections::HashMap;
use std::path::Path;
use std::sync::{Mutex, OnceLock};
use std::time::Duration;

use rusqlite::{Connection, Transaction, TransactionBehavior};
use wedgelight_plugin_api::PluginError;

/// Schema migrations: entry `i` takes a database from version `i` to `i + 1`.
/// SQLite keeps their `CREATE` text as written (`sqlite_master`), so the
/// files hold exactly the text earlier builds ran: change none, add one.
pub const MIGRATIONS: [&str; 2] = [
    // Version 1: tablets, sides, captures, annotations and the history.
    include_str!("../migrations/0001.sql"),
    // Version 2: the KU Leuven tablet numbers as columns, the image a side's
    // annotations target (W3C `target.source`) and a W3C id for every
    // annotation (a `urn:uuid:` for sides and annotations made under 1).
    include_str!("../migrations/0002.sql"),
];

/// The schema version this build writes.
pub const SCHEMA_VERSION: usize = MIGRATIONS.len();

/// How long a writer waits for another (the kiosk, another CLI run) to finish.
const BUSY_TIMEOUT: Duration = Duration::from_secs(30);

/// The first 16 bytes of every SQLite database file.
const SQLITE_HEADER: &[u8; 16] = b"SQLite format 3\0";

/// The open connections, by database file: one per file and process.
pub(crate) fn connections() -> &'static Mutex<HashMap<String, Connection>> {
    static C: OnceLock<Mutex<HashMap<String, Connection>>> = OnceLock::new();
    C.get_or_init(|| Mutex::new(HashMap::new()))
}

/// A failure of the database `db`, in one sentence naming it.
pub(crate) fn fail(db: &str, e: impl std::fmt::Display) -> PluginError {
    PluginError::failed(format!("annotation database {db}: {e}"))
}

/// A write transaction that takes the write lock at once, so that it waits
/// (busy timeout) for other writers instead of failing part-way.
pub(crate) fn immediate<'c>(
    conn: &'c Connection,
    db: &str,
) -> Result<Transaction<'c>, PluginError> {
    Transaction::new_unchecked(conn, TransactionBehavior::Immediate).map_err(|e| fail(db, e))
}

/// Refuses, before SQLite opens it, a file that is not a SQLite database.
fn check_file(path: &str) -> Result<(), PluginError> {
    use std::io::Read;
    let p = Path::new(path);
    let meta = match std::fs::metadata(p) {
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return match p.parent().filter(|d| !d.as_os_str().is_empty()) {
                Some(d) if !d.is_dir() => Err(fail(
                    path,
                    format!(
                        "it cannot be created, folder {} does not exist",
                        d.display()
                    ),
                )),
                _ => Ok(()),
            };
        }
        Err(e) => return Err(fail(path, format!("it cannot be read ({e})"))),
        Ok(m) => m,
    };
    if meta.is_dir() {
        return Err(fail(path, "it is a folder, not a database file"));
    }
    if meta.len() == 0 {
        return Ok(()); // SQLite's own new, empty database.
    }
    let mut head = [0u8; 16];
    let read = std::fs::File::open(p).and_then(|mut f| f.read_exact(&mut head));
    if let Err(e) = read {
        if e.kind() != std::io::ErrorKind::UnexpectedEof {
            return Err(fail(path, format!("it cannot be read ({e})")));
        }
    }
    if &head != SQLITE_HEADER || meta.len() < 512 {
        return Err(fail(
            path,
            "it is not a SQLite database (it does not start with the SQLite header); the file was left untouched",
        ));
    }
    Ok(())
}

fn user_version(conn: &Connection, db: &str) -> Result<usize, PluginError> {
    conn.query_row("PRAGMA user_version", [], |r| r.get::<_, i64>(0))
        .map(|v| usize::try_from(v).unwrap_or(usize::MAX))
        .map_err(|e| fail(db, e))
}

/// Opens (creating if need be) and upgrades the database. Nothing is
/// written before the file has been read and checked whole.
pub(crate) fn open(path: &str) -> Result<Connection, PluginError> {
    check_file(path)?;
    let conn =
        Connection::open(path).map_err(|e| fail(path, format!("it cannot be opened ({e})")))?;
    conn.busy_timeout(BUSY_TIMEOUT).map_err(|e| fail(path, e))?;
    let check: String = conn
        .query_row("PRAGMA quick_check(1)", [], |r| r.get(0))
        .map_err(|e| {
            fail(
                path,
                format!("it is not a usable SQLite database ({e}); the file was left untouched"),
            )
        })?;
    if check != "ok" {
        return Err(fail(
            path,
            format!("it is a damaged SQLite database ({check}); the file was left untouched"),
        ));
    }
    let version = user_version(&conn, path)?;
    if version > SCHEMA_VERSION {
        return Err(fail(
            path,
            format!("it has schema version {version}, newer than this build's {SCHEMA_VERSION}; update Wedgelight"),
        ));
    }
    wal(&conn, path)?;
    conn.pragma_update(None, "foreign_keys", "ON")
        .map_err(|e| fail(path, e))?;
    if version < SCHEMA_VERSION {
        migrate(&conn, path)?;
    }
    Ok(conn)
}

/// Switches the file to WAL. The switch needs the file to itself and SQLite
/// does not wait for that through the busy handler, so several processes
/// opening a new database at once are retried here, within the busy timeout.
fn wal(conn: &Connection, path: &str) -> Result<(), PluginError> {
    let started = std::time::Instant::now();
    loop {
        match conn.pragma_update(None, "journal_mode", "WAL") {
            Ok(()) => return Ok(()),
            Err(rusqlite::Error::SqliteFailure(e, _))
                if e.code == rusqlite::ErrorCode::DatabaseBusy
                    && started.elapsed() < BUSY_TIMEOUT =>
            {
                std::thread::sleep(std::time::Duration::from_millis(20));
            }
            Err(e) => return Err(fail(path, e)),
        }
    }
}

/// Runs the migrations the file lacks, all in one write transaction.
fn migrate(conn: &Connection, path: &str) -> Result<(), PluginError> {
    let tx = immediate(conn, path)?;
    // Another process may have upgraded it while we waited for the lock.
    let from = user_version(&tx, path)?;
    for (v, sql) in MIGRATIONS.iter().enumerate().skip(from) {
        tx.execute_batch(sql).map_err(|e| {
            fail(
                path,
                format!("upgrading from schema {v} to {} failed ({e})", v + 1),
            )
        })?;
    }
    tx.pragma_update(None, "user_version", SCHEMA_VERSION as i64)
        .map_err(|e| fail(path, e))?;
    tx.commit().map_err(|e| fail(path, e))
}
