//! `api/openapi.yaml` and the router agree: the same (method, path) pairs, and the live
//! server answers every documented one (no fallback 404, no 405).

use crate::helpers::spawn_app;
use std::collections::BTreeSet;

const METHODS: [&str; 5] = ["get", "post", "put", "patch", "delete"];

/// The (METHOD, path) pairs under `paths:`, read by indentation: paths at two spaces,
/// operations at four. The file is hand-written in exactly that layout.
fn documented() -> BTreeSet<(String, String)> {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/api/openapi.yaml"))
        .expect("api/openapi.yaml");
    let mut in_paths = false;
    let mut path = None;
    let mut out = BTreeSet::new();
    for line in text.lines() {
        if !line.starts_with(' ') && !line.is_empty() {
            in_paths = line == "paths:";
            continue;
        }
        if !in_paths {
            continue;
        }
        if let Some(p) = line.strip_prefix("  /") {
            path = Some(format!("/{}", p.trim_end_matches(':')));
        } else if let Some(op) = line.strip_prefix("    ").and_then(|l| l.strip_suffix(':'))
            && METHODS.contains(&op)
            && let Some(p) = &path
        {
            out.insert((op.to_uppercase(), p.clone()));
        }
    }
    out
}

fn routed() -> BTreeSet<(String, String)> {
    kerb_service::http::route_table()
        .into_iter()
        .flat_map(|(path, methods)| {
            methods
                .iter()
                .map(move |m| (m.to_string(), path.to_string()))
        })
        .collect()
}

#[test]
fn the_spec_and_the_route_table_list_the_same_operations() {
    let documented = documented();
    assert!(documented.len() >= 17, "spec parsed: {documented:?}");
    assert_eq!(documented, routed());
}

#[tokio::test]
async fn every_documented_operation_is_served() {
    let app = spawn_app().await;
    for (method, path) in documented() {
        let url = app.url(&path.replace("{id}", "00000000-0000-0000-0000-000000000000"));
        let method = reqwest::Method::from_bytes(method.as_bytes()).unwrap();
        let mut request = app.client.request(method.clone(), &url);
        if method == reqwest::Method::POST {
            request = request.json(&serde_json::json!({}));
        }
        let response = request.send().await.unwrap();
        assert_ne!(response.status(), 405, "{method} {path}");
        if response.status() == 404 {
            let body: serde_json::Value = response.json().await.unwrap();
            assert_ne!(body["error"]["message"], "no such route", "{method} {path}");
        }
    }
}

/// The `Hyperparameters` schema block of `api/openapi.yaml`: the JSON written below its key
/// (JSON is YAML's flow style, so the file stays one YAML document).
fn documented_hyperparameters(text: &str) -> serde_json::Value {
    const KEY: &str = "    Hyperparameters:";
    let start = text
        .find(&format!("\n{KEY}\n"))
        .expect("a Hyperparameters schema")
        + KEY.len()
        + 2;
    let block: String = text[start..]
        .lines()
        .take_while(|line| line.starts_with("      "))
        .collect::<Vec<_>>()
        .join("\n");
    serde_json::from_str(&block).expect("the Hyperparameters schema is JSON")
}

#[test]
fn the_hyperparameters_schema_is_the_one_the_code_checks_against() {
    let text = std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/api/openapi.yaml"))
        .expect("api/openapi.yaml");
    let generated = kerb_agent::run::presets::hyperparameter_schema();
    let pretty = serde_json::to_string_pretty(generated).unwrap();
    let indented: Vec<String> = pretty.lines().map(|l| format!("      {l}")).collect();
    assert_eq!(
        &documented_hyperparameters(&text),
        generated,
        "api/openapi.yaml's Hyperparameters schema is stale; put this under `    Hyperparameters:`\n{}",
        indented.join("\n")
    );
}
