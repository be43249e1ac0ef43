//! CSV output: field order taken from the record type itself, values from its JSON form, so
//! CSV columns and JSON keys cannot drift apart.

use serde::de::{self, Deserialize, Deserializer, Visitor};
use serde::forward_to_deserialize_any;
use serde_json::Value;

/// The field names of a plain (non-flattened) struct, in declaration order.
pub fn struct_fields<'de, T: Deserialize<'de>>() -> &'static [&'static str] {
    let mut fields: &'static [&'static str] = &[];
    let _ = T::deserialize(FieldProbe(&mut fields));
    fields
}

/// A deserializer that only records the field list serde hands to `deserialize_struct`.
struct FieldProbe<'a>(&'a mut &'static [&'static str]);

impl<'de> Deserializer<'de> for FieldProbe<'_> {
    type Error = de::value::Error;

    fn deserialize_any<V: Visitor<'de>>(self, _: V) -> Result<V::Value, Self::Error> {
        Err(de::Error::custom("field probe"))
    }

    fn deserialize_struct<V: Visitor<'de>>(
        self,
        _: &'static str,
        fields: &'static [&'static str],
        _: V,
    ) -> Result<V::Value, Self::Error> {
        *self.0 = fields;
        Err(de::Error::custom("field probe"))
    }

    forward_to_deserialize_any! {
        bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 f32 f64 char str string bytes byte_buf
        option unit unit_struct newtype_struct seq tuple tuple_struct map enum identifier
        ignored_any
    }
}

/// One CSV cell: empty for null, JSON text for nested values, quoted when needed.
pub fn cell(value: &Value) -> String {
    let text = match value {
        Value::Null => String::new(),
        Value::String(s) => s.clone(),
        Value::Bool(_) | Value::Number(_) => value.to_string(),
        Value::Array(_) | Value::Object(_) => value.to_string(),
    };
    if text.contains([',', '"', '\n', '\r']) {
        format!("\"{}\"", text.replace('"', "\"\""))
    } else {
        text
    }
}

/// Appends one row.
pub fn push_row<'a>(out: &mut String, cells: impl IntoIterator<Item = &'a str>) {
    let row: Vec<String> = cells
        .into_iter()
        .map(|c| cell(&Value::String(c.to_string())))
        .collect();
    out.push_str(&row.join(","));
    out.push('\n');
}

/// CSV of records whose type has a plain struct layout: a header of its field names, then
/// one row per record.
pub fn records<T: serde::Serialize + for<'de> Deserialize<'de>>(rows: &[T]) -> String {
    let fields = struct_fields::<T>();
    let mut out = String::new();
    push_row(&mut out, fields.iter().copied());
    for row in rows {
        let value = serde_json::to_value(row).unwrap_or(Value::Null);
        let cells: Vec<String> = fields
            .iter()
            .map(|f| cell(value.get(*f).unwrap_or(&Value::Null)))
            .collect();
        out.push_str(&cells.join(","));
        out.push('\n');
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run::{EpisodeRecord, ReturnSummary};

    #[test]
    fn fields_come_in_declaration_order() {
        assert_eq!(
            struct_fields::<ReturnSummary>(),
            ["count", "max", "min", "mean", "std", "variance"]
        );
        let episode = struct_fields::<EpisodeRecord>();
        assert_eq!(episode.first(), Some(&"episode"));
        assert_eq!(episode.last(), Some(&"end_reason"));
    }

    #[test]
    fn cells_are_quoted_when_needed() {
        assert_eq!(cell(&Value::Null), "");
        assert_eq!(cell(&Value::from("a,b")), "\"a,b\"");
        assert_eq!(cell(&Value::from("say \"hi\"")), "\"say \"\"hi\"\"\"");
        assert_eq!(cell(&Value::from(1.5)), "1.5");
    }

    #[test]
    fn summary_rows() {
        let s = ReturnSummary::of(&[1.0, 3.0]).unwrap();
        assert_eq!(
            records(&[s]),
            "count,max,min,mean,std,variance\n2,3.0,1.0,2.0,1.0,1.0\n"
        );
    }
}
