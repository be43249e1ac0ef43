//! The part of the W3C WebDriver protocol the tests use (a session, navigation, scripts,
//! elements, the alert, screenshots), as JSON over loopback HTTP with `reqwest`.
//!
//! Written here rather than taken from `fantoccini`: that crate's `webdriver` dependency
//! brings a second ICU stack that turns on `syn`'s `fold` feature, and so every proc macro,
//! and everything built with one, would be compiled twice in CI (once for `cargo test`, once
//! for `cargo build --bin kerb`). These dozen requests are the whole of what is needed.

use serde_json::{Value, json};

/// The key under which WebDriver returns an element reference.
const ELEMENT: &str = "element-6066-11e4-a52e-4f735466cecf";

/// A browser session on a WebDriver server.
pub(crate) struct Session {
    http: reqwest::Client,
    url: String,
}

/// A WebDriver error: its `error` code and message.
#[derive(Debug)]
pub(crate) struct WebDriverError {
    pub code: String,
    pub message: String,
}

impl std::fmt::Display for WebDriverError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.code, self.message)
    }
}

/// The `value` of a WebDriver answer, or its error.
async fn answer(response: reqwest::Result<reqwest::Response>) -> Result<Value, WebDriverError> {
    let failed = |message: String| WebDriverError {
        code: "transport".into(),
        message,
    };
    let body: Value = response
        .map_err(|e| failed(e.to_string()))?
        .json()
        .await
        .map_err(|e| failed(e.to_string()))?;
    let value = body.get("value").cloned().unwrap_or(Value::Null);
    match value.get("error").and_then(Value::as_str) {
        Some(code) => Err(WebDriverError {
            code: code.to_string(),
            message: value["message"].as_str().unwrap_or_default().to_string(),
        }),
        None => Ok(value),
    }
}

impl Session {
    /// Opens a session with `capabilities` (matched always) on the server at `driver`.
    pub(crate) async fn new(driver: &str, capabilities: Value) -> Result<Session, WebDriverError> {
        let http = reqwest::Client::new();
        let body = json!({ "capabilities": { "alwaysMatch": capabilities } });
        let value = answer(
            http.post(format!("{driver}/session"))
                .json(&body)
                .send()
                .await,
        )
        .await?;
        let id = value["sessionId"].as_str().unwrap_or_default();
        Ok(Session {
            url: format!("{driver}/session/{id}"),
            http,
        })
    }

    async fn post(&self, path: &str, body: Value) -> Result<Value, WebDriverError> {
        let url = format!("{}{path}", self.url);
        answer(self.http.post(url).json(&body).send().await).await
    }

    /// Navigates to `url`.
    pub(crate) async fn goto(&self, url: &str) -> Result<(), WebDriverError> {
        self.post("/url", json!({ "url": url })).await.map(drop)
    }

    /// Runs `script` (a function body) in the page and returns what it returns.
    pub(crate) async fn execute(&self, script: &str) -> Result<Value, WebDriverError> {
        self.post("/execute/sync", json!({ "script": script, "args": [] }))
            .await
    }

    /// The first element matching the CSS selector, if any.
    pub(crate) async fn find(&self, css: &str) -> Result<String, WebDriverError> {
        let value = self
            .post("/element", json!({ "using": "css selector", "value": css }))
            .await?;
        Ok(value[ELEMENT].as_str().unwrap_or_default().to_string())
    }

    /// Clicks an element.
    pub(crate) async fn click(&self, element: &str) -> Result<(), WebDriverError> {
        self.post(&format!("/element/{element}/click"), json!({}))
            .await
            .map(drop)
    }

    /// Empties an input.
    pub(crate) async fn clear(&self, element: &str) -> Result<(), WebDriverError> {
        self.post(&format!("/element/{element}/clear"), json!({}))
            .await
            .map(drop)
    }

    /// Types `text` into an element, key by key.
    pub(crate) async fn send_keys(&self, element: &str, text: &str) -> Result<(), WebDriverError> {
        self.post(
            &format!("/element/{element}/value"),
            json!({ "text": text }),
        )
        .await
        .map(drop)
    }

    /// Accepts the open `confirm()` or `alert()`.
    pub(crate) async fn accept_alert(&self) -> Result<(), WebDriverError> {
        self.post("/alert/accept", json!({})).await.map(drop)
    }

    /// The viewport as PNG bytes.
    pub(crate) async fn screenshot(&self) -> Result<Vec<u8>, WebDriverError> {
        let url = format!("{}/screenshot", self.url);
        let encoded = answer(self.http.get(url).send().await).await?;
        decode_base64(encoded.as_str().unwrap_or_default()).ok_or_else(|| WebDriverError {
            code: "screenshot".into(),
            message: "the screenshot is not base64".into(),
        })
    }

    /// Ends the session (the browser closes).
    pub(crate) async fn close(&self) {
        let _ = self.http.delete(&self.url).send().await;
    }
}

/// Standard base64 (with padding), as WebDriver sends screenshots.
fn decode_base64(text: &str) -> Option<Vec<u8>> {
    let sextet = |c: u8| match c {
        b'A'..=b'Z' => Some(c - b'A'),
        b'a'..=b'z' => Some(c - b'a' + 26),
        b'0'..=b'9' => Some(c - b'0' + 52),
        b'+' => Some(62),
        b'/' => Some(63),
        _ => None,
    };
    let digits: Vec<u8> = text
        .bytes()
        .filter(|c| !c.is_ascii_whitespace() && *c != b'=')
        .collect();
    let mut out = Vec::with_capacity(digits.len() * 3 / 4);
    for chunk in digits.chunks(4) {
        let mut bits = 0u32;
        for (i, &c) in chunk.iter().enumerate() {
            bits |= u32::from(sextet(c)?) << (18 - 6 * i);
        }
        out.extend_from_slice(&bits.to_be_bytes()[1..chunk.len()]);
    }
    Some(out)
}

#[test]
fn base64_decodes_what_it_should() {
    assert_eq!(decode_base64("aGVsbG8=").as_deref(), Some(&b"hello"[..]));
    assert_eq!(decode_base64("aGk=").as_deref(), Some(&b"hi"[..]));
    assert_eq!(decode_base64("YWJj").as_deref(), Some(&b"abc"[..]));
    assert_eq!(decode_base64("a$==").as_deref(), None);
}
