//! The one client of the annotation store plugin (`annotations`), for
//! `wedgelight db`, `publish` and the kiosk's annotation thread: one typed
//! method per operation, over the shared messages of
//! [`wedgelight_plugin_api::store`].

use std::path::{Path, PathBuf};

use crate::Error;

use serde::de::DeserializeOwned;
use serde_json::Value;
use wedgelight_plugin_api::store::{
    self, AnnotationQuery, Done, Dump, Found, History, HistoryEntry, Import, Imported, Opened,
    Records, Request, Table, TabletQuery, Written,
};
use wedgelight_plugin_api::{Kind, LoadedPlugin, PluginHost};

/// Why a call to the store failed.
#[derive(Debug)]
pub enum StoreError {
    /// The store refused or failed: its one sentence (naming the database).
    Refused(String),
    /// The request could not be written, or the answer read, as JSON.
    Json {
        /// The plugin's library.
        plugin: PathBuf,
        error: serde_json::Error,
    },
}

impl std::fmt::Display for StoreError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Refused(said) => f.write_str(said),
            Self::Json { plugin, error } => write!(
                f,
                "the annotation store plugin ({}) answered with JSON that is not valid: {error}",
                plugin.display()
            ),
        }
    }
}

impl std::error::Error for StoreError {}

/// One database file, through the annotation store plugin. Dropping it
/// closes the connection, which checkpoints the WAL: the database file
/// alone then holds everything.
#[derive(Debug)]
pub struct Store<'h> {
    plugin: &'h LoadedPlugin,
    db: String,
}

impl Drop for Store<'_> {
    fn drop(&mut self) {
        let _ = self.ask::<Done>(&Request::Close);
    }
}

impl<'h> Store<'h> {
    /// The annotation store plugin among those `host` loaded.
    #[must_use]
    pub fn plugin(host: &PluginHost) -> Option<&LoadedPlugin> {
        host.find(Kind::AnnotationStore, store::PLUGIN_ID)
    }

    /// The database file `db` (created and upgraded by the first request).
    #[must_use]
    pub fn new(plugin: &'h LoadedPlugin, db: String) -> Self {
        Self { plugin, db }
    }

    /// The database file, as the store names it.
    #[must_use]
    pub fn db(&self) -> &str {
        &self.db
    }

    /// Sends `request`; reads the answer as the `T` it gets.
    fn ask<T: DeserializeOwned>(&self, request: &Request) -> Result<T, StoreError> {
        let json = |error| StoreError::Json {
            plugin: self.plugin.path.clone(),
            error,
        };
        let text = store::request_json(&self.db, request).map_err(json)?;
        let answer = self
            .plugin
            .request(&text)
            .map_err(|e| StoreError::Refused(e.message))?;
        serde_json::from_str(&answer).map_err(json)
    }

    /// Opens (creating or upgrading) the file; its schema version.
    pub fn open(&self) -> Result<u64, StoreError> {
        Ok(self.ask::<Opened>(&Request::Open)?.schema_version)
    }

    /// Inserts `record` into `table`, or updates the one with its `id`.
    pub fn put(
        &self,
        table: Table,
        record: Value,
        author: Option<&str>,
    ) -> Result<Written, StoreError> {
        self.ask(&Request::put(table, record, author.map(str::to_owned)))
    }

    /// Record `id` of `table`, if there is one.
    pub fn get(&self, table: Table, id: i64) -> Result<Option<Value>, StoreError> {
        let found: Found = self.ask(&Request::Get { table, id })?;
        Ok(found.record.filter(|r| !r.is_null()))
    }

    /// Tablets, see [`TabletQuery`].
    pub fn find_tablets(&self, query: TabletQuery) -> Result<Vec<Value>, StoreError> {
        self.records(&Request::FindTablets(query))
    }

    /// The sides of tablet `tablet_id`, or every side.
    pub fn list_sides(&self, tablet_id: Option<i64>) -> Result<Vec<Value>, StoreError> {
        self.records(&Request::ListSides { tablet_id })
    }

    /// The captures of side `side_id`.
    pub fn list_captures(&self, side_id: i64) -> Result<Vec<Value>, StoreError> {
        self.records(&Request::ListCaptures { side_id })
    }

    /// Annotations, see [`AnnotationQuery`].
    pub fn list_annotations(&self, query: AnnotationQuery) -> Result<Vec<Value>, StoreError> {
        self.records(&Request::ListAnnotations(query))
    }

    /// The annotations of side `side_id`.
    pub fn side_annotations(&self, side_id: i64) -> Result<Vec<Value>, StoreError> {
        self.list_annotations(AnnotationQuery {
            side_id: Some(side_id),
            ..AnnotationQuery::default()
        })
    }

    fn records(&self, request: &Request) -> Result<Vec<Value>, StoreError> {
        Ok(self.ask::<Records>(request)?.records)
    }

    /// Tablets and annotations, all or none.
    pub fn import(&self, import: Import) -> Result<Imported, StoreError> {
        self.ask(&Request::Import(import))
    }

    /// Every record, read at one instant.
    pub fn dump(&self) -> Result<Dump, StoreError> {
        self.ask(&Request::Dump)
    }

    /// The edits of record `id` of `table`, oldest first.
    pub fn history(&self, table: Table, id: i64) -> Result<Vec<HistoryEntry>, StoreError> {
        Ok(self
            .ask::<History>(&Request::History { table, id })?
            .entries)
    }
}

/// A record's `id`, if it has a whole number there.
#[must_use]
pub fn record_id(record: &Value) -> Option<i64> {
    record.get("id").and_then(Value::as_i64)
}
/// The store of the database file `db`, opened (made when new, upgraded
/// when older) through the `annotations` plugin of `host`.
pub fn open_store<'h>(host: &'h PluginHost, db: &Path) -> Result<Store<'h>, Error> {
    let plugin = Store::plugin(host).ok_or_else(|| {
        let searched: Vec<String> = host
            .searched
            .iter()
            .map(|(d, _)| d.display().to_string())
            .collect();
        Error::new(format!(
            "the annotation store plugin `annotations` was not found in {}; build the workspace, or add the folder that holds it to the plugin folders",
            searched.join(", ")
        ))
    })?;
    let db = db
        .to_str()
        .ok_or_else(|| Error::new(format!("database path {} is not valid UTF-8", db.display())))?
        .to_owned();
    let store = Store::new(plugin, db);
    store.open()?;
    Ok(store)
}

/// A tablet by museum number, or else by id.
pub fn tablet(store: &Store<'_>, key: &str) -> Result<Value, Error> {
    let found = store.find_tablets(TabletQuery {
        museum_number: Some(key.to_owned()),
        ..TabletQuery::default()
    })?;
    if let Some(t) = found.into_iter().next() {
        return Ok(t);
    }
    if let Ok(id) = key.parse::<i64>() {
        if let Some(t) = store.get(Table::Tablets, id)? {
            return Ok(t);
        }
    }
    Err(Error::new(format!(
        "{} has no tablet with museum number or id {key:?}",
        store.db()
    )))
}

/// A record's id, which every record the store gives has.
pub fn id_of(store: &Store<'_>, record: &Value, what: &str) -> Result<i64, Error> {
    record_id(record).ok_or_else(|| {
        Error::new(format!(
            "annotation database {}: a {what} record has no id",
            store.db()
        ))
    })
}

/// A side record and its annotations.
pub type SideAnnotations = (Value, Vec<Value>);

/// A tablet (by museum number or id) with each side's annotations, for `publish`.
pub fn tablet_sides(
    host: &PluginHost,
    db: &Path,
    tablet: &str,
) -> Result<(Value, Vec<SideAnnotations>), Error> {
    if !db.is_file() {
        return Err(Error::new(format!(
            "annotation database {} does not exist",
            db.display()
        )));
    }
    let store = open_store(host, db)?;
    let t = self::tablet(&store, tablet)?;
    let mut out = Vec::new();
    for side in store.list_sides(record_id(&t))? {
        let annotations = store.side_annotations(id_of(&store, &side, "side")?)?;
        out.push((side, annotations));
    }
    Ok((t, out))
}

impl From<StoreError> for crate::Error {
    fn from(e: StoreError) -> Self {
        Self::new(e.to_string())
    }
}
