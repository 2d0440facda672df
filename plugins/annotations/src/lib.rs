//! The annotation store as a plugin: tablets, their sides and captures, and
//! annotations on regions of a side, in SQLite (rusqlite, bundled), with
//! versioned schema migrations, an edit history and WAL so that the kiosk
//! and the CLI can use one database at once.
//!
//! Requests and answers are the typed messages of
//! [`wedgelight_plugin_api::store`]; on the wire,
//! `{"version": 1, "db": PATH, "op": ...}`:
//!
//! | op | fields | answer |
//! | --- | --- | --- |
//! | `open` | | `schema_version` |
//! | `put_tablet` / `put_side` / `put_capture` / `put_annotation` | the record (with `id` to update), `author` | `id`, `action` |
//! | `get` | `table`, `id` | `record` |
//! | `find_tablets` | `museum_number`, `collection_number`, `p_number` or `text` | `records` |
//! | `list_sides` | `tablet_id` (all sides without it) | `records` |
//! | `list_captures` | `side_id` | `records` |
//! | `list_annotations` | any of `side_id`, `text`, `museum_number`, `p_number`, `w3c_id` | `records` |
//! | `import` | `tablets`, `annotations` (`{"source", "record"}`), `tablet_id`, `author` | counts; all or nothing |
//! | `dump` | | `tablets`, `sides`, `annotations`, read at one instant |
//! | `delete` | `table`, `id`, `author` | |
//! | `close` | | (the connection is closed; the next request reopens it) |
//! | `history` | `table`, `id` | `entries` (old and new record, author, time) |
//!
//! Records are stored whole as JSON (any Unicode survives), with the fields
//! that are searched also in columns. Every write runs in an immediate
//! transaction, so concurrent writers (threads or processes) wait for each
//! other (up to the busy timeout) instead of failing or losing a write.
//!
//! A file is checked before anything is written to it: one that is not a
//! SQLite database, or a damaged one, is refused with a sentence naming it
//! and left byte for byte as it was.
//!
//! Modules: `schema` (the file, the migrations in `migrations/000N.sql`),
//! `ops` (reading a request, the operations), `put` (writing one record),
//! `import`.

mod import;
mod ops;
mod put;
mod schema;
#[cfg(test)]
mod tests;

use serde_json::Value;
use wedgelight_plugin_api::{export_plugins, store, AnnotationStore, Context, PluginError};

pub use schema::{MIGRATIONS, SCHEMA_VERSION};

/// The `annotations` plugin.
#[derive(Debug, Clone, Copy, Default)]
pub struct Store;

impl AnnotationStore for Store {
    fn handle(&self, request_json: &str, _ctx: &Context<'_>) -> Result<String, PluginError> {
        let req: Value = serde_json::from_str(request_json)
            .map_err(|e| PluginError::bad_input(format!("the request is not JSON: {e}")))?;
        let answer = ops::handle(&req)?;
        store::answer_json(&answer)
            .map_err(|e| PluginError::failed(format!("the answer cannot be written as JSON: {e}")))
    }
}

export_plugins! {
    annotation_store "annotations", "Tablets, sides, captures and annotations in SQLite, with history" => Store,
}
