//! The dashboard: `GET /` and its assets under `/ui/`, embedded in the binary at build time
//! (`include_bytes!` of `crates/kerb-service/dashboard/`), so nothing is fetched from
//! anywhere else at run time and `cargo build` needs no Node.
//!
//! The page is a client of the public API and nothing more: every number it shows comes
//! from `/v1`, with the bearer token the user types when the service has one. So these
//! routes are open (like the probes): they hold no job data, only the page and the few
//! constants it needs (presets and their hyperparameters, episode rules, the human line),
//! written into the page from the same definitions the API uses.

use super::Route;
use super::error::ApiError;
use axum::extract::Path;
use axum::http::{HeaderName, header};
use axum::response::{IntoResponse, Response};
use axum::routing::get;
use kerb_agent::run::{EpisodeRules, Preset};
use kerb_plot as plot;
use serde::Serialize;
use serde_json::{Map, Value};
use std::collections::BTreeMap;
use std::sync::LazyLock;
use strum::VariantNames;

/// The dashboard routes.
pub fn routes() -> Vec<Route> {
    vec![
        Route::new("/", &["GET"], get(index)),
        Route::new("/ui/{file}", &["GET"], get(asset)),
    ]
}

/// One embedded file, served at `/ui/<name>`.
struct Asset {
    name: &'static str,
    content_type: &'static str,
    bytes: &'static [u8],
}

/// An [`Asset`] from `$dir$name` under `crates/kerb-service/dashboard/`, served by its name.
macro_rules! asset {
    ($dir:literal, $name:literal, $content_type:expr) => {
        Asset {
            name: $name,
            content_type: $content_type,
            bytes: include_bytes!(concat!("../../dashboard/", $dir, $name)),
        }
    };
}

const JS: &str = "text/javascript; charset=utf-8";
const CSS: &str = "text/css; charset=utf-8";

/// Everything `index.html` loads. A file left out of this list is a 404 in the browser
/// test, which loads every page.
const ASSETS: &[Asset] = &[
    asset!("", "app.css", CSS),
    asset!("js/", "api.js", JS),
    asset!("js/", "sse.js", JS),
    asset!("js/", "format.js", JS),
    asset!("js/", "chart.js", JS),
    asset!("js/", "jobs.js", JS),
    asset!("js/", "job.js", JS),
    asset!("js/", "compare.js", JS),
    asset!("js/", "submit.js", JS),
    asset!("js/", "experiments.js", JS),
    asset!("js/", "main.js", JS),
    asset!("vendor/uplot/", "uPlot.iife.min.js", JS),
    asset!("vendor/uplot/", "uPlot.min.css", CSS),
];

const INDEX: &str = include_str!("../../dashboard/index.html");
/// Where [`INDEX`] takes the page's constants.
const CONFIG_SLOT: &str = "<!-- kerb-config -->";

/// Only this origin's scripts, styles, pictures and connections; `blob:` for the replay GIF
/// and downloads fetched with the token. uPlot sizes its elements with inline styles.
const CSP: &str = "default-src 'self'; img-src 'self' blob: data:; style-src 'self' 'unsafe-inline'; \
                   object-src 'none'; base-uri 'none'; frame-ancestors 'none'";

/// What the page needs to know that the API does not list: the presets with their resolved
/// hyperparameters (the form's defaults and the names an override may use), the episode
/// rules, the moving-average window and the paper's human score of the PNG curve.
#[derive(Serialize)]
struct PageConfig {
    human_return: f64,
    average_window: usize,
    presets: BTreeMap<&'static str, Map<String, Value>>,
    default_preset: &'static str,
    rules: &'static [&'static str],
}

fn page_config() -> PageConfig {
    let presets = Preset::VARIANTS
        .iter()
        .filter_map(|name| {
            let preset: Preset = name.parse().ok()?;
            Some((*name, preset.hyperparameters().to_map()))
        })
        .collect();
    PageConfig {
        human_return: plot::HUMAN_RETURN,
        average_window: plot::DEFAULT_WINDOW,
        presets,
        default_preset: Preset::default().into(),
        rules: EpisodeRules::VARIANTS,
    }
}

/// The page with its constants written in, as JSON a script reads (`<` escaped so no value
/// can close the element).
static PAGE: LazyLock<String> = LazyLock::new(|| {
    let json = serde_json::to_string(&page_config())
        .unwrap_or_else(|_| "{}".into())
        .replace('<', "\\u003c");
    let script = format!(r#"<script id="kerb-config" type="application/json">{json}</script>"#);
    INDEX.replacen(CONFIG_SLOT, &script, 1)
});

/// Headers every dashboard response carries: revalidate (the files change with the binary),
/// never sniff.
fn headers(content_type: &'static str) -> [(HeaderName, &'static str); 3] {
    [
        (header::CONTENT_TYPE, content_type),
        (header::CACHE_CONTROL, "no-cache"),
        (header::X_CONTENT_TYPE_OPTIONS, "nosniff"),
    ]
}

async fn index() -> Response {
    (
        headers("text/html; charset=utf-8"),
        [(header::CONTENT_SECURITY_POLICY, CSP)],
        PAGE.as_str(),
    )
        .into_response()
}

async fn asset(Path(file): Path<String>) -> Result<Response, ApiError> {
    let found = ASSETS
        .iter()
        .find(|a| a.name == file)
        .ok_or_else(|| ApiError::not_found("dashboard file", &file))?;
    Ok((headers(found.content_type), found.bytes).into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_page_carries_its_constants() {
        let start = PAGE
            .find(r#"type="application/json">"#)
            .expect("config script")
            + 24;
        let end = PAGE[start..].find("</script>").expect("closed") + start;
        let config: Value = serde_json::from_str(&PAGE[start..end]).expect("valid JSON");
        assert_eq!(config["human_return"], plot::HUMAN_RETURN);
        assert_eq!(config["presets"].as_object().map(Map::len), Some(3));
        assert!(config["presets"]["kerb"]["gamma"].is_number());
        assert!(!PAGE.contains(CONFIG_SLOT));
    }

    #[test]
    fn every_file_the_page_names_is_embedded() {
        let names: Vec<&str> = ASSETS.iter().map(|a| a.name).collect();
        for part in PAGE.split("/ui/").skip(1) {
            let name = part.split('"').next().unwrap_or_default();
            assert!(names.contains(&name), "{name} is not embedded");
        }
        let modules = ASSETS.iter().filter(|a| a.name.ends_with(".js"));
        for module in modules {
            let text = std::str::from_utf8(module.bytes).expect("UTF-8");
            for import in text.split("from \"./").skip(1) {
                let name = import.split('"').next().unwrap_or_default();
                assert!(names.contains(&name), "{} imports {name}", module.name);
            }
        }
    }
}
