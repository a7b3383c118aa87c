//! One shard line: the JSON object of a label or a retraction (see the `shard` module docs).

use serde::{Deserialize, Serialize};

use crate::labels::format::{
    Answer, Endpoint, Invalid, PairId, PairKind, PairLabel, Record, Retraction, SCHEMA_VERSION,
};

#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
enum Op {
    Label,
    Retract,
}

/// How a label line is written: the fields in a fixed order, `schema` and `op` first.
#[derive(Serialize)]
struct LabelLineOut<'a> {
    schema: u32,
    op: Op,
    pair: &'a PairId,
    kind: PairKind,
    a: &'a Endpoint,
    b: &'a Endpoint,
    answer: Answer,
    annotator: &'a str,
    time: &'a str,
    shown_ms: u64,
    #[serde(skip_serializing_if = "std::ops::Not::not")]
    repeat: bool,
}

#[derive(Serialize)]
struct RetractLineOut<'a> {
    schema: u32,
    op: Op,
    pair: &'a PairId,
    annotator: &'a str,
    time: &'a str,
    #[serde(skip_serializing_if = "Option::is_none")]
    repeat: Option<bool>,
}

/// Any line, as read: one flat struct (no serde tagging or flattening, which buffer every line
/// and would triple the parse time of a big merge).
#[derive(Deserialize)]
struct LineIn {
    schema: u32,
    op: Op,
    pair: PairId,
    #[serde(default)]
    kind: Option<PairKind>,
    #[serde(default)]
    a: Option<Endpoint>,
    #[serde(default)]
    b: Option<Endpoint>,
    #[serde(default)]
    answer: Option<Answer>,
    annotator: String,
    time: String,
    #[serde(default)]
    shown_ms: Option<u64>,
    /// A label's, or which answer a retraction withdraws (absent: the latest).
    #[serde(default)]
    repeat: Option<bool>,
}

/// The JSON line (with its `\n`) for a record.
pub fn encode_record(record: &Record) -> Vec<u8> {
    let mut line = match record {
        Record::Label(l) => serde_json::to_vec(&LabelLineOut {
            schema: SCHEMA_VERSION,
            op: Op::Label,
            pair: &l.pair,
            kind: l.kind,
            a: &l.a,
            b: &l.b,
            answer: l.answer,
            annotator: &l.annotator,
            time: &l.time,
            shown_ms: l.shown_ms,
            repeat: l.repeat,
        }),
        Record::Retract(r) => serde_json::to_vec(&RetractLineOut {
            schema: SCHEMA_VERSION,
            op: Op::Retract,
            pair: &r.pair,
            annotator: &r.annotator,
            time: &r.time,
            repeat: r.repeat,
        }),
    }
    .expect("label records always serialize");
    line.push(b'\n');
    line
}

/// Parses and validates one line (without its `\n`). The error says what is wrong, without the
/// position (the caller adds file:line).
pub fn decode_record(line: &[u8]) -> std::result::Result<Record, String> {
    let raw: LineIn = match serde_json::from_slice(line) {
        Ok(r) => r,
        Err(e) => return Err(explain_bad_line(line, &e)),
    };
    if raw.schema != SCHEMA_VERSION {
        return Err(format!(
            "schema {} is not supported (this wrizz reads schema {SCHEMA_VERSION})",
            raw.schema
        ));
    }
    let record = match raw.op {
        Op::Label => {
            let missing = |f: &str| format!("label line without \"{f}\"");
            Record::Label(PairLabel {
                pair: raw.pair,
                kind: raw.kind.ok_or_else(|| missing("kind"))?,
                a: raw.a.ok_or_else(|| missing("a"))?,
                b: raw.b.ok_or_else(|| missing("b"))?,
                answer: raw.answer.ok_or_else(|| missing("answer"))?,
                annotator: raw.annotator,
                time: raw.time,
                shown_ms: raw.shown_ms.ok_or_else(|| missing("shown_ms"))?,
                repeat: raw.repeat.unwrap_or(false),
            })
        }
        Op::Retract => Record::Retract(Retraction {
            pair: raw.pair,
            annotator: raw.annotator,
            time: raw.time,
            repeat: raw.repeat,
        }),
    };
    validate_record(&record).map_err(|e| e.to_string())?;
    Ok(record)
}

/// The rules every record obeys (see `format::validate_pair`).
pub fn validate_record(record: &Record) -> std::result::Result<(), Invalid> {
    match record {
        Record::Label(l) => l.validate(),
        Record::Retract(r) if r.annotator.is_empty() => Err(Invalid::Empty("annotator")),
        Record::Retract(r) => crate::labels::format::check_time(&r.time),
    }
}

// A wrong schema makes every other error beside the point: say that first.
fn explain_bad_line(line: &[u8], e: &serde_json::Error) -> String {
    #[derive(Deserialize)]
    struct Schema {
        schema: Option<serde_json::Value>,
    }
    if let Ok(Schema { schema }) = serde_json::from_slice::<Schema>(line) {
        match schema {
            Some(serde_json::Value::Number(n)) if n.as_u64() == Some(SCHEMA_VERSION as u64) => {}
            Some(s) => {
                return format!(
                    "schema {s} is not supported (this wrizz reads schema {SCHEMA_VERSION})"
                )
            }
            None => return "no \"schema\" field: not a wrizz shard line".to_string(),
        }
    }
    let msg = e.to_string();
    match msg.rfind(" at line ") {
        Some(i) => format!("{} (column {})", &msg[..i], e.column()),
        None => msg,
    }
}
