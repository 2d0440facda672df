//! `wedgelight serve SITE [--port N]`: the web edition on localhost for a
//! quick look (pages that fetch tiles cannot run from file://).

use std::net::{IpAddr, SocketAddr};
use std::path::{Component, Path, PathBuf};
use std::sync::Arc;

use crate::CliError;

#[derive(Debug, Clone, clap::Args)]
pub struct ServeArgs {
    /// A folder written by `wedgelight publish` (any static folder works).
    pub site: PathBuf,
    /// Port to listen on (0: any free port; the one chosen is printed).
    #[arg(long, default_value_t = 8000)]
    pub port: u16,
    /// Address to listen on; the default, loopback, is reachable from this machine only.
    #[arg(long, default_value = "127.0.0.1")]
    pub bind: IpAddr,
}

/// Percent-decodes a URL path; `None` when it is malformed or not UTF-8.
fn percent_decode(s: &str) -> Option<String> {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        if b[i] == b'%' {
            let hex = std::str::from_utf8(b.get(i + 1..i + 3)?).ok()?;
            out.push(u8::from_str_radix(hex, 16).ok()?);
            i += 3;
        } else {
            out.push(b[i]);
            i += 1;
        }
    }
    String::from_utf8(out).ok()
}

/// Why a request gets no file.
#[derive(Debug, PartialEq, Eq)]
pub enum Refusal {
    BadRequest,
    Forbidden,
    NotFound,
}

/// The file under `root` (canonical) that `url` names; nothing outside
/// `root` is ever served, neither by `..` nor through a symbolic link.
pub fn resolve(root: &Path, url: &str) -> Result<PathBuf, Refusal> {
    let path = url.split(['?', '#']).next().unwrap_or("");
    let decoded = percent_decode(path).ok_or(Refusal::BadRequest)?;
    let mut rel = PathBuf::new();
    for part in decoded.split('/') {
        match part {
            "" | "." => {}
            ".." => return Err(Refusal::Forbidden),
            p if p.contains(['\\', '\0']) => return Err(Refusal::Forbidden),
            p => {
                // A part that is itself a path (a Windows prefix) is refused.
                if Path::new(p)
                    .components()
                    .any(|c| !matches!(c, Component::Normal(_)))
                {
                    return Err(Refusal::Forbidden);
                }
                rel.push(p);
            }
        }
    }
    let mut full = root.join(&rel);
    if full.is_dir() {
        full.push("index.html");
    }
    let canonical = std::fs::canonicalize(&full).map_err(|_| Refusal::NotFound)?;
    if !canonical.starts_with(root) {
        return Err(Refusal::Forbidden);
    }
    if !canonical.is_file() {
        return Err(Refusal::NotFound);
    }
    Ok(canonical)
}

fn content_type(path: &Path) -> &'static str {
    match path
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .as_deref()
    {
        Some("html" | "htm") => "text/html; charset=utf-8",
        Some("js" | "mjs") => "text/javascript; charset=utf-8",
        Some("css") => "text/css; charset=utf-8",
        Some("json") => "application/json",
        Some("dzi" | "xml") => "application/xml",
        Some("png") => "image/png",
        Some("jpg" | "jpeg") => "image/jpeg",
        Some("svg") => "image/svg+xml",
        Some("txt") => "text/plain; charset=utf-8",
        Some("ptm" | "rti") => "application/octet-stream",
        _ => "application/octet-stream",
    }
}

fn header(name: &str, value: &str) -> Option<tiny_http::Header> {
    tiny_http::Header::from_bytes(name.as_bytes(), value.as_bytes()).ok()
}

fn answer(root: &Path, request: tiny_http::Request) {
    use tiny_http::{Method, Response};
    let status = |code: u16, text: &str| Response::from_string(text).with_status_code(code);
    let reply = match request.method() {
        Method::Get | Method::Head => match resolve(root, request.url()) {
            Ok(path) => match std::fs::File::open(&path) {
                Ok(file) => {
                    let mut r = Response::from_file(file);
                    if let Some(h) = header("Content-Type", content_type(&path)) {
                        r = r.with_header(h);
                    }
                    if let Some(h) = header("Cache-Control", "no-cache") {
                        r = r.with_header(h);
                    }
                    request.respond(r)
                }
                Err(_) => request.respond(status(404, "not found\n")),
            },
            Err(Refusal::BadRequest) => request.respond(status(400, "bad request\n")),
            Err(Refusal::Forbidden) => request.respond(status(403, "forbidden\n")),
            Err(Refusal::NotFound) => request.respond(status(404, "not found\n")),
        },
        _ => request.respond(status(405, "only GET and HEAD\n")),
    };
    // A browser that went away mid-answer is no error of ours.
    let _ = reply;
}

pub fn run(args: &ServeArgs) -> Result<(), CliError> {
    if !args.site.is_dir() {
        return Err(CliError::new(format!(
            "site folder {} does not exist; make one with `wedgelight publish RESULT_DIR --out {}`",
            args.site.display(),
            args.site.display()
        )));
    }
    let root = std::fs::canonicalize(&args.site).map_err(|e| {
        CliError::new(format!(
            "site folder {} cannot be read: {e}",
            args.site.display()
        ))
    })?;
    if !root.join("index.html").is_file() {
        eprintln!(
            "warning: {} has no index.html; it is served as it is",
            args.site.display()
        );
    }
    let addr = SocketAddr::new(args.bind, args.port);
    let server = tiny_http::Server::http(addr)
        .map_err(|e| CliError::new(format!("cannot listen on {addr}: {e}")))?;
    let bound = server.server_addr().to_ip().unwrap_or(addr);
    let host = match bound.ip() {
        IpAddr::V6(ip) => format!("[{ip}]"),
        IpAddr::V4(ip) => ip.to_string(),
    };
    println!(
        "Serving {} at http://{host}:{}/ (Ctrl-C stops it).",
        args.site.display(),
        bound.port()
    );
    if !bound.ip().is_loopback() {
        eprintln!("warning: {bound} is reachable from other machines");
    }
    use std::io::Write as _;
    let _ = std::io::stdout().flush();
    let server = Arc::new(server);
    // A browser asks for many tiles at once: a few workers answer them.
    let workers: Vec<_> = (0..4)
        .map(|i| {
            let (server, root) = (Arc::clone(&server), root.clone());
            std::thread::Builder::new()
                .name(format!("wedgelight-serve-{i}"))
                .spawn(move || {
                    while let Ok(request) = server.recv() {
                        answer(&root, request);
                    }
                })
        })
        .collect::<Result<_, _>>()
        .map_err(|e| CliError::new(format!("cannot start the server's threads: {e}")))?;
    for w in workers {
        let _ = w.join();
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn paths_outside_the_site_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        let site = dir.path().join("site");
        std::fs::create_dir_all(site.join("obverse")).unwrap();
        std::fs::write(site.join("index.html"), "hi").unwrap();
        std::fs::write(site.join("obverse/a b.png"), "png").unwrap();
        std::fs::write(dir.path().join("secret.txt"), "no").unwrap();
        let root = std::fs::canonicalize(&site).unwrap();
        assert_eq!(resolve(&root, "/").unwrap(), root.join("index.html"));
        assert_eq!(
            resolve(&root, "/obverse/a%20b.png?x=1").unwrap(),
            root.join("obverse/a b.png")
        );
        assert_eq!(resolve(&root, "/../secret.txt"), Err(Refusal::Forbidden));
        assert_eq!(
            resolve(&root, "/obverse/%2e%2e/%2e%2e/secret.txt"),
            Err(Refusal::Forbidden)
        );
        assert_eq!(resolve(&root, "/%zz"), Err(Refusal::BadRequest));
        assert_eq!(resolve(&root, "/missing.png"), Err(Refusal::NotFound));
        #[cfg(unix)]
        {
            std::os::unix::fs::symlink(dir.path().join("secret.txt"), site.join("link.txt"))
                .unwrap();
            assert_eq!(resolve(&root, "/link.txt"), Err(Refusal::Forbidden));
        }
    }
}
