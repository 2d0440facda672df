//! `wedgelight plugins`: what the plugin host finds, and what it refuses.

use crate::cli::PluginArgs;
use crate::CliError;

/// Lists every plugin found and every file refused; exits 0 either way.
pub fn run(args: &PluginArgs, json: bool) -> Result<(), CliError> {
    let host = args.host();
    if json {
        let doc = serde_json::json!({
            "abi_version": wedgelight_plugin_api::ABI_VERSION,
            "plugins": host.plugins.iter().map(|p| serde_json::json!({
                "id": p.id,
                "kind": p.kind.name(),
                "version": p.version,
                "description": p.description,
                "path": p.path.display().to_string(),
                "origin": p.origin.name(),
            })).collect::<Vec<_>>(),
            "refused": host.refused.iter().map(|r| serde_json::json!({
                "path": r.path.display().to_string(),
                "reason": r.reason,
            })).collect::<Vec<_>>(),
            "searched": host.searched.iter().map(|(d, o)| serde_json::json!({
                "dir": d.display().to_string(),
                "origin": o.name(),
            })).collect::<Vec<_>>(),
        });
        println!("{}", serde_json::to_string_pretty(&doc).unwrap_or_default());
        return Ok(());
    }
    println!(
        "Plugins (ABI version {}):",
        wedgelight_plugin_api::ABI_VERSION
    );
    if host.plugins.is_empty() {
        println!("  (none)");
    }
    let width = host.plugins.iter().map(|p| p.id.len()).max().unwrap_or(0);
    for p in &host.plugins {
        println!(
            "  {:width$}  {:16}  {:8}  {} ({})",
            p.id,
            p.kind.name(),
            p.version,
            p.path.display(),
            p.origin.name()
        );
    }
    if !host.refused.is_empty() {
        println!("Refused:");
        for r in &host.refused {
            println!("  {}: {}", r.path.display(), r.reason);
        }
    }
    println!("Searched, in order:");
    for (dir, origin) in &host.searched {
        println!("  {} ({})", dir.display(), origin.name());
    }
    Ok(())
}
