//! W3C Web Annotation JSON (what OpenLIME and IIIF viewers exchange) to and
//! from the annotation store's records.
//!
//! An annotation here is one `TextualBody` on one region of one image: a
//! `FragmentSelector` (`xywh=`, in pixels) becomes a box, an `SvgSelector`
//! (`polygon`, `rect`, or a `path` of straight lines) a polygon or a box.
//! What the record does not model (other properties, the selector as
//! written, the motivation and purpose, the creator as given) is kept
//! beside it, so that exporting an imported annotation gives it back.

use serde_json::{json, Map, Value};

/// The JSON-LD context of the Web Annotation model.
pub const CONTEXT: &str = "http://www.w3.org/ns/anno.jsonld";

/// Properties of an annotation the record models; the rest is kept as is.
const KNOWN: [&str; 10] = [
    "@context",
    "id",
    "type",
    "motivation",
    "body",
    "bodyValue",
    "target",
    "creator",
    "created",
    "wedgelight",
];

/// One annotation read from W3C JSON: the image it targets, and the record.
#[derive(Debug, Clone, PartialEq)]
pub struct Imported {
    pub source: String,
    pub record: Value,
}

fn has_type(v: &Value, name: &str) -> bool {
    match v.get("type") {
        Some(Value::String(s)) => s == name,
        Some(Value::Array(a)) => a.iter().any(|t| t.as_str() == Some(name)),
        _ => false,
    }
}

fn type_name(v: &Value) -> String {
    match v.get("type") {
        Some(Value::String(s)) => s.clone(),
        Some(other) => other.to_string(),
        None => "(no type)".into(),
    }
}

/// The annotations of a document: one annotation, an array of them, an
/// `AnnotationPage` with `items` (and embedded `next` pages), or an
/// `AnnotationCollection` with `items` or an embedded `first` page.
pub fn items(doc: &Value) -> Result<Vec<&Value>, String> {
    match doc {
        Value::Array(a) => Ok(a.iter().collect()),
        Value::Object(_) if has_type(doc, "AnnotationPage") => page_items(doc),
        Value::Object(o) if has_type(doc, "AnnotationCollection") => {
            if o.contains_key("items") {
                return page_items(doc);
            }
            match o.get("first") {
                Some(first @ Value::Object(_)) => page_items(first),
                Some(Value::String(iri)) => Err(format!(
                    "the AnnotationCollection's first page is only linked ({iri}); embed its pages"
                )),
                _ => Err("the AnnotationCollection has neither `items` nor an embedded `first` page".into()),
            }
        }
        Value::Object(o)
            if has_type(doc, "Annotation") || o.contains_key("target") || o.contains_key("body") =>
        {
            Ok(vec![doc])
        }
        Value::Object(_) => Err(format!(
            "it holds a {}, not an Annotation, an array of them, an AnnotationPage or an AnnotationCollection",
            type_name(doc)
        )),
        _ => Err("it holds neither a JSON object nor an array".into()),
    }
}

fn page_items(page: &Value) -> Result<Vec<&Value>, String> {
    let mut out = Vec::new();
    let mut page = page;
    loop {
        match page.get("items") {
            Some(Value::Array(a)) => out.extend(a.iter()),
            _ => return Err(format!("its {} has no `items` array", type_name(page))),
        }
        match page.get("next") {
            None | Some(Value::Null) => return Ok(out),
            Some(next @ Value::Object(_)) => page = next,
            Some(Value::String(iri)) => {
                return Err(format!(
                    "its next page is only linked ({iri}); embed the pages"
                ))
            }
            Some(_) => return Err("its `next` page is neither embedded nor linked".into()),
        }
    }
}

/// A short name for an item in messages: its `id`, when it has one.
#[must_use]
pub fn item_id(item: &Value) -> Option<&str> {
    item.get("id").and_then(Value::as_str)
}

/// The record's kind of text from a body's purpose or the motivation.
#[must_use]
fn kind_from(purpose: Option<&Value>, motivation: Option<&Value>) -> &'static str {
    let first = |v: Option<&Value>| -> Option<String> {
        match v? {
            Value::String(s) => Some(s.clone()),
            Value::Array(a) => a.iter().find_map(Value::as_str).map(str::to_owned),
            _ => None,
        }
    };
    for word in [first(purpose), first(motivation)].into_iter().flatten() {
        let word = word
            .rsplit([':', '#', '/'])
            .next()
            .unwrap_or(&word)
            .to_owned();
        match word.as_str() {
            "identifying" | "classifying" | "tagging" => return "reading",
            "transcribing" | "supplementing" => return "transliteration",
            "commenting" | "describing" | "assessing" | "questioning" | "replying" | "editing"
            | "highlighting" | "linking" | "bookmarking" | "moderating" => return "comment",
            _ => {}
        }
    }
    "comment"
}

/// The motivation a record of `kind` gets when none was imported.
#[must_use]
fn motivation_of(kind: &str) -> &'static str {
    match kind {
        "reading" => "identifying",
        "transliteration" => "transcribing",
        _ => "commenting",
    }
}

/// A number as JSON: whole numbers as integers, so `10` stays `10`.
#[must_use]
fn num(x: f64) -> Value {
    if x.fract() == 0.0 && x.abs() < 9.0e15 {
        Value::from(x as i64)
    } else {
        Value::from(x)
    }
}

fn numbers(text: &str) -> Result<Vec<f64>, String> {
    text.split(|c: char| c == ',' || c.is_whitespace())
        .filter(|s| !s.is_empty())
        .map(|s| {
            s.parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| format!("{s:?} is not a number"))
        })
        .collect()
}

/// `xywh=x,y,w,h` or `xywh=pixel:x,y,w,h` to a box.
fn fragment_region(value: &str) -> Result<Value, String> {
    let v = value.trim();
    let rest = v.strip_prefix("xywh=").ok_or_else(|| {
        format!("its FragmentSelector value {value:?} is not a media fragment `xywh=x,y,w,h`")
    })?;
    if rest.starts_with("percent:") {
        return Err(format!(
            "its FragmentSelector {value:?} is in percent; only pixel regions are supported"
        ));
    }
    let rest = rest.strip_prefix("pixel:").unwrap_or(rest);
    let n = numbers(rest).map_err(|e| format!("its FragmentSelector {value:?}: {e}"))?;
    if n.len() != 4 || n[2] <= 0.0 || n[3] <= 0.0 {
        return Err(format!(
            "its FragmentSelector {value:?} is not four numbers x,y,w,h with a positive width and height"
        ));
    }
    Ok(json!({ "box": n.into_iter().map(num).collect::<Vec<_>>() }))
}

/// The value of attribute `name` inside one SVG tag's text.
fn attribute<'a>(tag: &'a str, name: &str) -> Option<&'a str> {
    let mut from = 0;
    while let Some(at) = tag[from..].find(name) {
        let start = from + at;
        from = start + name.len();
        let before_ok = tag[..start]
            .chars()
            .next_back()
            .is_some_and(char::is_whitespace);
        let after = tag[from..].trim_start();
        if let (true, Some(after)) = (before_ok, after.strip_prefix('=')) {
            let after = after.trim_start();
            let quote = after.chars().next().filter(|c| *c == '"' || *c == '\'')?;
            let body = &after[1..];
            return body.find(quote).map(|end| &body[..end]);
        }
    }
    None
}

/// The text of the first `<name ...>` tag.
fn tag<'a>(svg: &'a str, name: &str) -> Option<&'a str> {
    let open = format!("<{name}");
    let mut from = 0;
    while let Some(at) = svg[from..].find(&open) {
        let start = from + at + open.len();
        let next = svg[start..].chars().next();
        if next.is_some_and(|c| c.is_whitespace() || c == '/' || c == '>') {
            let end = svg[start..].find('>').map_or(svg.len(), |e| start + e);
            return Some(&svg[start..end]);
        }
        from = start;
    }
    None
}

fn polygon(points: &[f64], what: &str) -> Result<Value, String> {
    if !points.len().is_multiple_of(2) || points.len() < 6 {
        return Err(format!(
            "its SvgSelector {what} does not hold at least three x,y points"
        ));
    }
    let pts: Vec<Value> = points
        .chunks(2)
        .map(|p| json!([num(p[0]), num(p[1])]))
        .collect();
    Ok(json!({ "polygon": pts }))
}

/// A path of straight lines (`M`, `L`, `Z`, absolute) to its points.
fn path_points(d: &str) -> Result<Vec<f64>, String> {
    let mut spaced = String::with_capacity(d.len() + 8);
    for c in d.chars() {
        if c.is_ascii_alphabetic() && c != 'e' && c != 'E' {
            spaced.push(' ');
            spaced.push(c);
            spaced.push(' ');
        } else {
            spaced.push(c);
        }
    }
    let mut out = Vec::new();
    for token in spaced.split(|c: char| c == ',' || c.is_whitespace()) {
        match token {
            "" | "M" | "L" | "Z" | "z" => {}
            t if t.chars().all(|c| c.is_ascii_alphabetic()) => {
                return Err(format!(
                    "its SvgSelector path uses the command {t:?}; only straight lines (M, L, Z) are supported"
                ))
            }
            t => out.push(
                t.parse::<f64>()
                    .ok()
                    .filter(|x| x.is_finite())
                    .ok_or_else(|| format!("its SvgSelector path holds {t:?}, not a number"))?,
            ),
        }
    }
    // A closed path may repeat its first point at the end.
    if out.len() >= 8 && out[..2] == out[out.len() - 2..] {
        out.truncate(out.len() - 2);
    }
    Ok(out)
}

/// An SVG with a `polygon`, a `rect` or a straight-line `path` to a region.
fn svg_region(svg: &str) -> Result<Value, String> {
    if let Some(t) = tag(svg, "polygon").or_else(|| tag(svg, "polyline")) {
        let points = attribute(t, "points")
            .ok_or_else(|| "its SvgSelector polygon has no `points`".to_owned())?;
        let n = numbers(points).map_err(|e| format!("its SvgSelector polygon: {e}"))?;
        return polygon(&n, "polygon");
    }
    if let Some(t) = tag(svg, "rect") {
        let get = |name: &str| -> Result<f64, String> {
            let v = attribute(t, name).unwrap_or("0");
            v.trim()
                .trim_end_matches("px")
                .parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| {
                    format!("its SvgSelector rect has {name}={v:?}, not a number of pixels")
                })
        };
        let (x, y, w, h) = (get("x")?, get("y")?, get("width")?, get("height")?);
        if w <= 0.0 || h <= 0.0 {
            return Err("its SvgSelector rect has no positive width and height".into());
        }
        return Ok(json!({ "box": [num(x), num(y), num(w), num(h)] }));
    }
    if let Some(t) = tag(svg, "path") {
        let d = attribute(t, "d").ok_or_else(|| "its SvgSelector path has no `d`".to_owned())?;
        return polygon(&path_points(d)?, "path");
    }
    Err("its SvgSelector holds no polygon, rect or path".into())
}

/// The region a selector describes.
fn selector_region(selector: &Value) -> Result<Value, String> {
    let value = selector.get("value").and_then(Value::as_str);
    if has_type(selector, "FragmentSelector") {
        fragment_region(value.ok_or("its FragmentSelector has no `value`")?)
    } else if has_type(selector, "SvgSelector") {
        svg_region(
            value.ok_or("its SvgSelector has no `value` (an SVG given by IRI cannot be read)")?,
        )
    } else {
        Err(format!(
            "its selector type {} is not known (FragmentSelector with xywh=, or SvgSelector)",
            type_name(selector)
        ))
    }
}

fn rest(obj: &Map<String, Value>, known: &[&str]) -> Map<String, Value> {
    obj.iter()
        .filter(|(k, _)| !known.contains(&k.as_str()))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect()
}

/// The target's source and selector; a string target is `IRI#xywh=...`.
fn target(item: &Value) -> Result<(String, Value, Map<String, Value>), String> {
    let t = match item.get("target") {
        None | Some(Value::Null) => return Err("it has no target".into()),
        Some(Value::Array(a)) if a.len() == 1 => &a[0],
        Some(Value::Array(a)) => {
            return Err(format!("it has {} targets; one is supported", a.len()))
        }
        Some(t) => t,
    };
    if let Some(iri) = t.as_str() {
        let (source, fragment) = iri
            .split_once('#')
            .ok_or_else(|| format!("its target {iri:?} has no region (#xywh=...)"))?;
        let selector = json!({ "type": "FragmentSelector", "value": fragment });
        return Ok((source.to_owned(), selector, Map::new()));
    }
    let obj = t
        .as_object()
        .ok_or("its target is neither an object nor an IRI")?;
    let source = obj
        .get("source")
        .and_then(Value::as_str)
        .ok_or("its target has no `source` (the image it is on)")?;
    let selector = match obj.get("selector") {
        None | Some(Value::Null) => {
            return Err("its target has no selector (FragmentSelector with xywh=, or SvgSelector)".into())
        }
        // Alternatives of one region: the first this store reads.
        Some(Value::Array(alts)) => alts
            .iter()
            .find(|s| has_type(s, "FragmentSelector") || has_type(s, "SvgSelector"))
            .cloned()
            .ok_or_else(|| {
                let types: Vec<String> = alts.iter().map(type_name).collect();
                format!(
                    "its selector types {} are not known (FragmentSelector with xywh=, or SvgSelector)",
                    types.join(", ")
                )
            })?,
        Some(s) => s.clone(),
    };
    Ok((
        source.to_owned(),
        selector,
        rest(obj, &["source", "selector"]),
    ))
}

/// One W3C annotation to a record (and the image its target names).
pub fn from_w3c(item: &Value) -> Result<Imported, String> {
    let obj = item.as_object().ok_or("it is not a JSON object")?;
    if obj.contains_key("type") && !has_type(item, "Annotation") {
        return Err(format!("it is a {}, not an Annotation", type_name(item)));
    }
    let id = match obj.get("id") {
        None | Some(Value::Null) => None,
        Some(Value::String(s)) => Some(s.clone()),
        Some(_) => return Err("its `id` is not a string".into()),
    };
    let body = match (obj.get("body"), obj.get("bodyValue")) {
        (Some(Value::Array(a)), _) if a.len() == 1 => a[0].clone(),
        (Some(Value::Array(a)), _) => {
            return Err(format!(
                "it has {} bodies; one TextualBody is supported",
                a.len()
            ))
        }
        (Some(b @ Value::Object(_)), _) => b.clone(),
        (Some(Value::String(iri)), _) => {
            return Err(format!(
                "its body is only linked ({iri}); a TextualBody with the text is needed"
            ))
        }
        (None, Some(Value::String(text))) => json!({ "type": "TextualBody", "value": text }),
        _ => return Err("it has no body (a TextualBody with the text)".into()),
    };
    if body.get("type").is_some() && !has_type(&body, "TextualBody") {
        return Err(format!(
            "its body is a {}; only TextualBody is supported",
            type_name(&body)
        ));
    }
    let text = body
        .get("value")
        .and_then(Value::as_str)
        .ok_or("its TextualBody has no text `value`")?;
    let body_obj = body.as_object().cloned().unwrap_or_default();
    let (source, selector, target_rest) = target(item)?;
    let region = selector_region(&selector)?;
    let motivation = obj.get("motivation").cloned();
    let purpose = body_obj.get("purpose").cloned();
    let mut record_body = Map::new();
    record_body.insert(
        "kind".into(),
        Value::from(kind_from(purpose.as_ref(), motivation.as_ref())),
    );
    record_body.insert("text".into(), Value::from(text));
    for key in ["language", "format", "purpose"] {
        if let Some(v) = body_obj.get(key) {
            record_body.insert(key.into(), v.clone());
        }
    }
    let body_rest = rest(
        &body_obj,
        &["type", "value", "language", "format", "purpose"],
    );
    if !body_rest.is_empty() {
        record_body.insert("w3c_extra".into(), Value::Object(body_rest));
    }
    let mut record = Map::new();
    if let Some(id) = id {
        record.insert("w3c_id".into(), Value::from(id));
    }
    record.insert("region".into(), region);
    record.insert("body".into(), Value::Object(record_body));
    record.insert("selector".into(), selector);
    if let Some(m) = motivation {
        record.insert("motivation".into(), m);
    }
    if let Some(c) = obj.get("creator") {
        let name = match c {
            Value::String(s) => Some(s.as_str()),
            _ => c
                .get("name")
                .or_else(|| c.get("nickname"))
                .and_then(Value::as_str),
        };
        if let Some(name) = name {
            record.insert("author".into(), Value::from(name));
        }
        record.insert("creator".into(), c.clone());
    }
    if let Some(c) = obj.get("created") {
        record.insert("created".into(), c.clone());
    }
    if let Some(light) = obj.get("wedgelight").and_then(|w| w.get("light")) {
        record.insert("light".into(), light.clone());
    }
    if !target_rest.is_empty() {
        record.insert("target_extra".into(), Value::Object(target_rest));
    }
    let extra = rest(obj, &KNOWN);
    if !extra.is_empty() {
        record.insert("w3c_extra".into(), Value::Object(extra));
    }
    Ok(Imported {
        source,
        record: Value::Object(record),
    })
}

fn fmt_num(v: &Value) -> String {
    v.as_f64().map_or_else(|| v.to_string(), |x| format!("{x}"))
}

/// A selector for a region, when none was imported (or the region changed).
#[must_use]
fn selector_for(region: &Value) -> Value {
    if let Some(b) = region.get("box").and_then(Value::as_array) {
        let v: Vec<String> = b.iter().map(fmt_num).collect();
        return json!({
            "type": "FragmentSelector",
            "conformsTo": "http://www.w3.org/TR/media-frags/",
            "value": format!("xywh=pixel:{}", v.join(",")),
        });
    }
    let points: Vec<String> = region
        .get("polygon")
        .and_then(Value::as_array)
        .map(|pts| {
            pts.iter()
                .map(|p| {
                    let xy = p.as_array().map(Vec::as_slice).unwrap_or_default();
                    xy.iter().map(fmt_num).collect::<Vec<_>>().join(",")
                })
                .collect()
        })
        .unwrap_or_default();
    json!({
        "type": "SvgSelector",
        "value": format!("<svg xmlns=\"http://www.w3.org/2000/svg\"><polygon points=\"{}\"/></svg>", points.join(" ")),
    })
}

/// A record (and the source of its side) to a W3C annotation.
#[must_use]
pub fn to_w3c(record: &Value, source: &str) -> Value {
    let mut out = Map::new();
    if let Some(Value::Object(extra)) = record.get("w3c_extra") {
        out.extend(extra.iter().map(|(k, v)| (k.clone(), v.clone())));
    }
    if let Some(id) = record.get("w3c_id") {
        out.insert("id".into(), id.clone());
    }
    out.insert("type".into(), Value::from("Annotation"));
    let body = record.get("body").cloned().unwrap_or_default();
    let kind = body
        .get("kind")
        .and_then(Value::as_str)
        .unwrap_or("comment");
    // An imported motivation and purpose stay while they still say the kind.
    let (motivation, purpose) = (record.get("motivation"), body.get("purpose"));
    let faithful = kind_from(purpose, motivation) == kind;
    out.insert(
        "motivation".into(),
        match motivation {
            Some(m) if faithful => m.clone(),
            _ => Value::from(motivation_of(kind)),
        },
    );
    if let Some(c) = record.get("creator") {
        out.insert("creator".into(), c.clone());
    } else if let Some(a) = record.get("author").and_then(Value::as_str) {
        out.insert("creator".into(), json!({ "type": "Person", "name": a }));
    }
    if let Some(c) = record.get("created") {
        out.insert("created".into(), c.clone());
    }
    let mut b = Map::new();
    if let Some(Value::Object(extra)) = body.get("w3c_extra") {
        b.extend(extra.iter().map(|(k, v)| (k.clone(), v.clone())));
    }
    b.insert("type".into(), Value::from("TextualBody"));
    b.insert(
        "value".into(),
        body.get("text").cloned().unwrap_or_else(|| Value::from("")),
    );
    for key in ["language", "format"] {
        if let Some(v) = body.get(key) {
            b.insert(key.into(), v.clone());
        }
    }
    if let (Some(p), true) = (purpose, faithful) {
        b.insert("purpose".into(), p.clone());
    }
    out.insert("body".into(), Value::Object(b));
    let region = record.get("region").cloned().unwrap_or_default();
    // The selector as imported, unless the region has been edited since.
    let selector = match record.get("selector") {
        Some(s) if selector_region(s).is_ok_and(|r| r == region) => s.clone(),
        _ => selector_for(&region),
    };
    let mut t = Map::new();
    if let Some(Value::Object(extra)) = record.get("target_extra") {
        t.extend(extra.iter().map(|(k, v)| (k.clone(), v.clone())));
    }
    t.insert("source".into(), Value::from(source));
    t.insert("selector".into(), selector);
    out.insert("target".into(), Value::Object(t));
    if let Some(light) = record.get("light") {
        out.insert("wedgelight".into(), json!({ "light": light }));
    }
    Value::Object(out)
}

/// Annotations as one `AnnotationPage`.
#[must_use]
pub fn page(items: Vec<Value>) -> Value {
    json!({ "@context": CONTEXT, "type": "AnnotationPage", "items": items })
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn selectors_become_regions() {
        assert_eq!(
            fragment_region("xywh=pixel:10,20,30.5,40").unwrap(),
            json!({"box": [10, 20, 30.5, 40]})
        );
        assert!(fragment_region("xywh=percent:1,2,3,4").is_err());
        assert!(fragment_region("t=10").is_err());
        assert_eq!(
            svg_region("<svg><polygon points='1,2 3,4 5,6'></polygon></svg>").unwrap(),
            json!({"polygon": [[1, 2], [3, 4], [5, 6]]})
        );
        assert_eq!(
            svg_region("<svg><path d=\"M1 2L3 4L5 6Z\"/></svg>").unwrap(),
            json!({"polygon": [[1, 2], [3, 4], [5, 6]]})
        );
        assert_eq!(
            svg_region("<svg><rect x=\"1\" y=\"2\" width=\"3\" height=\"4\"/></svg>").unwrap(),
            json!({"box": [1, 2, 3, 4]})
        );
        assert!(svg_region("<svg><circle r='3'/></svg>").is_err());
        assert!(svg_region("<svg><path d='M1 2 C 3 4 5 6 7 8'/></svg>").is_err());
    }

    #[test]
    fn an_annotation_comes_back_as_it_went_in() {
        let a = json!({
            "id": "urn:x:1", "type": "Annotation", "motivation": "transcribing",
            "creator": {"type": "Person", "name": "Ṣilli-Šamaš"}, "created": "2024-01-02T03:04:05Z",
            "label": "line 1",
            "body": {"type": "TextualBody", "value": "ᵈUTU ša₂", "language": "akk-Latn", "format": "text/plain"},
            "target": {"source": "https://x/obv.jpg", "type": "Image",
                       "selector": {"type": "SvgSelector", "value": "<svg><polygon points='1,2 3,4 5,6'/></svg>"}}
        });
        let imp = from_w3c(&a).unwrap();
        assert_eq!(imp.record["body"]["kind"], "transliteration");
        assert_eq!(imp.record["author"], "Ṣilli-Šamaš");
        assert_eq!(to_w3c(&imp.record, &imp.source), a);
    }

    #[test]
    fn an_edited_region_gets_a_new_selector() {
        let a = json!({"type": "Annotation", "body": {"type": "TextualBody", "value": "x"},
            "target": {"source": "s", "selector": {"type": "FragmentSelector", "value": "xywh=1,2,3,4"}}});
        let mut r = from_w3c(&a).unwrap().record;
        r["region"] = json!({"box": [5, 6, 7, 8]});
        assert_eq!(
            to_w3c(&r, "s")["target"]["selector"]["value"],
            "xywh=pixel:5,6,7,8"
        );
        assert_eq!(to_w3c(&r, "s")["motivation"], "commenting");
    }
}
