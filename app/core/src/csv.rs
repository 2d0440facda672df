//! The little CSV (RFC 4180) that tablet records need: a header row, fields
//! quoted when they hold a comma, a quote, a line break or edge spaces.

use std::fmt;

/// Where a CSV text is malformed (the line is 1-based).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct CsvError {
    pub line: usize,
    pub message: String,
}

impl fmt::Display for CsvError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "line {}: {}", self.line, self.message)
    }
}

/// One record; each row is `(line it starts on, fields)`.
pub type Rows = Vec<(usize, Vec<String>)>;

/// Parses CSV text (a leading byte-order mark, LF or CRLF line ends);
/// lines that are wholly empty are skipped.
pub fn parse(text: &str) -> Result<Rows, CsvError> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut rows = Vec::new();
    let mut row: Vec<String> = Vec::new();
    let mut field = String::new();
    let mut line = 1;
    let mut row_line = 1;
    let mut chars = text.chars().peekable();
    // Whether the current row has any content (a field or a separator).
    let mut started = false;
    while let Some(c) = chars.next() {
        match c {
            '"' if field.is_empty() => {
                started = true;
                let quote_line = line;
                loop {
                    match chars.next() {
                        None => {
                            return Err(CsvError {
                                line: quote_line,
                                message: "a quoted field is never closed".into(),
                            })
                        }
                        Some('"') if chars.peek() == Some(&'"') => {
                            chars.next();
                            field.push('"');
                        }
                        Some('"') => break,
                        Some(ch) => {
                            if ch == '\n' {
                                line += 1;
                            }
                            field.push(ch);
                        }
                    }
                }
                match chars.peek() {
                    None | Some(',' | '\n' | '\r') => {}
                    Some(other) => {
                        return Err(CsvError {
                            line,
                            message: format!("{other:?} follows a closing quote; a quote inside a quoted field is written twice"),
                        })
                    }
                }
            }
            ',' => {
                started = true;
                row.push(take(&mut field));
            }
            '\r' if chars.peek() == Some(&'\n') => {}
            '\n' | '\r' => {
                if started || !field.is_empty() {
                    row.push(take(&mut field));
                    rows.push((row_line, std::mem::take(&mut row)));
                }
                started = false;
                line += 1;
                row_line = line;
            }
            ch => {
                started = true;
                field.push(ch);
            }
        }
    }
    if started || !field.is_empty() {
        row.push(take(&mut field));
        rows.push((row_line, row));
    }
    Ok(rows)
}

fn take(field: &mut String) -> String {
    std::mem::take(field)
}

/// Appends one row (with its line end, CRLF as RFC 4180 says).
pub fn write_row(out: &mut String, fields: &[&str]) {
    for (i, f) in fields.iter().enumerate() {
        if i > 0 {
            out.push(',');
        }
        let quote = f.is_empty() && fields.len() == 1
            || f.contains([',', '"', '\n', '\r'])
            || f.starts_with(' ')
            || f.ends_with(' ');
        if quote {
            out.push('"');
            out.push_str(&f.replace('"', "\"\""));
            out.push('"');
        } else {
            out.push_str(f);
        }
    }
    out.push_str("\r\n");
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn awkward_fields_survive() {
        let fields = [
            "a,b",
            "say \"ša₂\"",
            "two\nlines",
            "",
            " edge ",
            "crlf\r\nline",
        ];
        let mut text = String::new();
        write_row(&mut text, &["h1", "h2", "h3", "h4", "h5", "h6"]);
        write_row(&mut text, &fields);
        let rows = parse(&text).unwrap();
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[1].0, 2);
        assert_eq!(rows[1].1, fields);
    }

    #[test]
    fn malformed_text_names_the_line() {
        let e = parse("a,b\n\"open,x\n").unwrap_err();
        assert_eq!(e.line, 2);
        let e = parse("a\n\"x\"y\n").unwrap_err();
        assert_eq!(e.line, 2);
        assert_eq!(
            parse("\u{feff}a,b\r\n\r\n1,\"\"\n").unwrap(),
            vec![
                (1, vec!["a".into(), "b".into()]),
                (3, vec!["1".into(), String::new()])
            ]
        );
    }
}
