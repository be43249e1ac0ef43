//! Reading per-episode CSVs (`episodes.csv`, `kerb eval --out`) as tests compare them.

use std::path::Path;

/// A per-episode CSV file's rows without the wall-time column (the only one that is not
/// reproducible).
pub(crate) fn rows_without_wall_time(path: &Path) -> Vec<Vec<String>> {
    let mut reader = csv::Reader::from_path(path).unwrap();
    let headers = reader.headers().unwrap().clone();
    let wall = headers.iter().position(|h| h == "wall_time_s").unwrap();
    reader
        .records()
        .map(|r| {
            let r = r.unwrap();
            r.iter()
                .enumerate()
                .filter(|(i, _)| *i != wall)
                .map(|(_, v)| v.to_string())
                .collect()
        })
        .collect()
}
