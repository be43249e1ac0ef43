//! CSV output. Field order is taken from the record type itself (the same serde field names
//! JSON uses), so CSV columns and JSON keys cannot drift apart.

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

/// The text of one CSV cell holding a JSON value: empty for null, a string as it is, JSON
/// text for the rest. `csv::Writer` adds the quoting.
pub fn cell_text(value: &Value) -> String {
    match value {
        Value::Null => String::new(),
        Value::String(s) => s.clone(),
        Value::Bool(_) | Value::Number(_) | Value::Array(_) | Value::Object(_) => value.to_string(),
    }
}

/// CSV of JSON values: `header`, then one record per row, each value written as
/// [`cell_text`] and quoted by `csv::Writer` where it needs to be.
pub fn value_table<'a>(
    header: impl IntoIterator<Item = &'a str>,
    rows: impl IntoIterator<Item = Vec<&'a Value>>,
) -> Result<Vec<u8>, ::csv::Error> {
    let mut writer = ::csv::Writer::from_writer(Vec::new());
    writer.write_record(header)?;
    for row in rows {
        writer.write_record(row.into_iter().map(cell_text))?;
    }
    writer.into_inner().map_err(|e| e.into_error().into())
}

/// CSV of records whose type has a plain struct layout: a header of its field names, then
/// one row per record, serialised straight from the typed rows by `csv::Writer` (no JSON
/// detour: that costs an allocated `Value` tree per row). Cells hold the JSON form's values:
/// floats as the shortest text that round-trips (the spelling of a large exponent differs:
/// `1e21` here, `1e+21` in JSON), `None` empty, quoting as needed. A non-finite float, which
/// JSON writes as `null`, comes out as `inf`/`NaN` (SQLite keeps no NaN, so only an infinity
/// can come back from the store).
pub fn records<T: serde::Serialize + for<'de> Deserialize<'de>>(
    rows: &[T],
) -> Result<Vec<u8>, ::csv::Error> {
    // The header is written from the type, not from the first row, so an empty table
    // still names its columns.
    let mut writer = ::csv::WriterBuilder::new()
        .has_headers(false)
        .from_writer(Vec::with_capacity(128 * (rows.len() + 1)));
    writer.write_record(struct_fields::<T>())?;
    for row in rows {
        writer.serialize(row)?;
    }
    writer.into_inner().map_err(|e| e.into_error().into())
}

#[cfg(test)]
mod tests {
    use super::*;
    use kerb_agent::run::{EpisodeRecord, ReturnSummary};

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
        let values = [
            Value::Null,
            Value::from("a,b"),
            Value::from("say \"hi\""),
            Value::from(1.5),
        ];
        let text = value_table(["a", "b", "c", "d"], [values.iter().collect()]).unwrap();
        assert_eq!(
            String::from_utf8(text).unwrap(),
            "a,b,c,d\n,\"a,b\",\"say \"\"hi\"\"\",1.5\n"
        );
    }

    /// The JSON-cell rendering the typed writer replaced: a header, then each row's JSON
    /// values as cells.
    fn via_json<T: serde::Serialize + for<'de> Deserialize<'de>>(rows: &[T]) -> String {
        let fields = struct_fields::<T>();
        let values: Vec<Value> = rows
            .iter()
            .map(|row| serde_json::to_value(row).unwrap())
            .collect();
        let cells = values
            .iter()
            .map(|v| fields.iter().map(|f| &v[*f]).collect());
        String::from_utf8(value_table(fields.iter().copied(), cells).unwrap()).unwrap()
    }

    #[test]
    fn episode_rows_match_their_json_values() {
        let record = |n: u64, end_reason: &str, td_loss: Option<f64>| EpisodeRecord {
            episode: n,
            seed: u64::MAX - n,
            steps: 1000,
            decisions: 250,
            episodic_return: -0.1 * n as f64 + 1e-17,
            clipped_return: None,
            tiles_visited: 3,
            total_tiles: 280,
            exploration_rate: 1.0 / 3.0,
            td_loss,
            q_values: Some(1e21),
            global_step: 1000 * (n + 1),
            wall_time_s: 0.000123,
            end_reason: end_reason.into(),
        };
        let rows = [
            record(0, "truncated", Some(0.5)),
            record(1, "odd, \"quoted\"\nreason", None),
            record(2, "", Some(-0.0)),
        ];
        let (typed, json) = (
            String::from_utf8(records(&rows).unwrap()).unwrap(),
            via_json(&rows),
        );
        // Split on the record terminator only outside quotes: row 1 holds a quoted newline.
        let cells = |text: &str| -> Vec<Vec<String>> {
            ::csv::ReaderBuilder::new()
                .has_headers(false)
                .from_reader(text.as_bytes())
                .records()
                .map(|r| r.unwrap().iter().map(String::from).collect())
                .collect()
        };
        let (typed_cells, json_cells) = (cells(&typed), cells(&json));
        assert_eq!(typed_cells.len(), 4, "{typed}");
        for (a, b) in typed_cells
            .iter()
            .flatten()
            .zip(json_cells.iter().flatten())
        {
            match (a.parse::<f64>(), b.parse::<f64>()) {
                (Ok(x), Ok(y)) => assert_eq!(x.to_bits(), y.to_bits(), "{a} vs {b}"),
                _ => assert_eq!(a, b),
            }
        }
        assert_eq!(
            typed_cells.iter().map(Vec::len).collect::<Vec<_>>(),
            json_cells.iter().map(Vec::len).collect::<Vec<_>>()
        );
        assert!(typed.contains(",1e21,"), "{typed}");
        let empty: [EpisodeRecord; 0] = [];
        let header = String::from_utf8(records(&empty).unwrap()).unwrap();
        assert_eq!(header, via_json(&empty));
        assert!(header.starts_with("episode,seed,") && header.ends_with("end_reason\n"));
    }

    #[test]
    fn summary_rows() {
        let s = ReturnSummary::of(&[1.0, 3.0]).unwrap();
        assert_eq!(
            String::from_utf8(records(&[s]).unwrap()).unwrap(),
            "count,max,min,mean,std,variance\n2,3.0,1.0,2.0,1.0,1.0\n"
        );
    }
}
