//! `wedgelight serve SITE [--port N]`: the web edition on localhost for a
//! quick look (pages that fetch tiles cannot run from file://).
//!
//! A small HTTP/1.1 server of the standard library's sockets: GET and HEAD
//! of files, one request per connection, a thread per connection. (tiny_http
//! 0.12 was tried first: its connection pool now and then left a browser's
//! request unread for the 300 s until another connection closed.)

use std::io::{Read, Write};
use std::net::{IpAddr, SocketAddr, TcpListener, TcpStream};
use std::path::{Component, Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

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

/// The longest request head read (request line and headers).
const MAX_HEAD_BYTES: usize = 16 * 1024;

/// Reads a request's head; `None` when the client sent no whole head.
fn read_head(stream: &mut TcpStream) -> Option<String> {
    let mut head = Vec::with_capacity(1024);
    let mut buf = [0u8; 2048];
    while !head.windows(4).any(|w| w == b"\r\n\r\n") {
        if head.len() > MAX_HEAD_BYTES {
            return None;
        }
        let n = stream.read(&mut buf).ok()?;
        if n == 0 {
            return None;
        }
        head.extend_from_slice(&buf[..n]);
    }
    String::from_utf8(head).ok()
}

fn respond(
    stream: &mut TcpStream,
    code: u16,
    reason: &str,
    kind: &str,
    len: u64,
) -> std::io::Result<()> {
    // One request per connection: nothing is left waiting on a kept-alive socket.
    write!(
        stream,
        "HTTP/1.1 {code} {reason}\r\nContent-Type: {kind}\r\nContent-Length: {len}\r\nCache-Control: no-cache\r\nX-Content-Type-Options: nosniff\r\nConnection: close\r\n\r\n"
    )
}

/// Answers one connection: GET or HEAD of a file under `root`.
fn answer(root: &Path, mut stream: TcpStream) {
    let _ = stream.set_read_timeout(Some(Duration::from_secs(30)));
    let _ = stream.set_write_timeout(Some(Duration::from_secs(60)));
    let plain = "text/plain; charset=utf-8";
    let Some(head) = read_head(&mut stream) else {
        let _ = respond(&mut stream, 400, "Bad Request", plain, 0);
        return;
    };
    let mut parts = head.lines().next().unwrap_or("").split_whitespace();
    let (method, target) = (parts.next().unwrap_or(""), parts.next().unwrap_or(""));
    let head_only = method == "HEAD";
    let status = |stream: &mut TcpStream, code: u16, reason: &str| {
        let body = format!("{reason}\n");
        if respond(stream, code, reason, plain, body.len() as u64).is_ok() && !head_only {
            let _ = stream.write_all(body.as_bytes());
        }
    };
    if method != "GET" && !head_only {
        status(&mut stream, 405, "Method Not Allowed");
        return;
    }
    match resolve(root, target) {
        Ok(path) => match std::fs::File::open(&path) {
            Ok(mut file) => {
                let len = file.metadata().map(|m| m.len()).unwrap_or(0);
                if respond(&mut stream, 200, "OK", content_type(&path), len).is_ok() && !head_only {
                    // A browser that went away mid-answer is no error of ours.
                    let _ = std::io::copy(&mut file, &mut stream);
                }
            }
            Err(_) => status(&mut stream, 404, "Not Found"),
        },
        Err(Refusal::BadRequest) => status(&mut stream, 400, "Bad Request"),
        Err(Refusal::Forbidden) => status(&mut stream, 403, "Forbidden"),
        Err(Refusal::NotFound) => status(&mut stream, 404, "Not Found"),
    }
    let _ = stream.flush();
    let _ = stream.shutdown(std::net::Shutdown::Write);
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
    let listener = TcpListener::bind(addr)
        .map_err(|e| CliError::new(format!("cannot listen on {addr}: {e}")))?;
    let bound = listener.local_addr().unwrap_or(addr);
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
    let _ = std::io::stdout().flush();
    let root = Arc::new(root);
    // A thread per connection: a browser opens a handful at once, and none
    // waits behind another.
    for stream in listener.incoming() {
        let Ok(stream) = stream else { continue };
        let root = Arc::clone(&root);
        let _ = std::thread::Builder::new()
            .name("wedgelight-serve".into())
            .spawn(move || answer(&root, stream));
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
