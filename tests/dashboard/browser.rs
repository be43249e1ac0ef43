//! Headless Chromium under chromedriver, driven over WebDriver, and the few page helpers the
//! tests share (wait for a condition in the page or an element, type, click, screenshot).

use crate::webdriver::Session;
use kerb_service::testing::needed;
use serde_json::{Value, json};
use std::os::unix::process::CommandExt;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Browsers tried on `PATH` when `KERB_TEST_CHROMIUM` is not set (Debian's first).
const BROWSERS: [&str; 3] = ["chromium", "chromium-browser", "google-chrome"];
/// The window every page is drawn in, screenshots included.
const WINDOW: (u32, u32) = (1440, 1100);

/// `name` on `PATH`, or the program an environment variable names.
fn program(variable: &str, names: &[&str]) -> Result<PathBuf, String> {
    if let Some(path) = std::env::var_os(variable) {
        return Ok(PathBuf::from(path));
    }
    let path = std::env::var_os("PATH").unwrap_or_default();
    std::env::split_paths(&path)
        .flat_map(|dir| names.iter().map(move |name| dir.join(name)))
        .find(|candidate| candidate.is_file())
        .ok_or_else(|| {
            format!(
                "none of {names:?} on PATH and {variable} not set \
                 (Debian: apt-get install chromium chromium-driver)"
            )
        })
}

fn free_port() -> u16 {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").expect("a free port");
    listener.local_addr().expect("its address").port()
}

/// A browser session of its own: chromedriver (in a process group of its own, so that its
/// Chromium goes with it) and a fresh profile.
pub(crate) struct Browser {
    session: Session,
    driver: Child,
    _profile: tempfile::TempDir,
}

impl Browser {
    /// A new headless session, or `None` (said on stderr) when Chromium or chromedriver is
    /// not installed and services are not required.
    pub(crate) async fn start(test: &str) -> Option<Browser> {
        let chromium = needed(test, program("KERB_TEST_CHROMIUM", &BROWSERS))?;
        let chromedriver = needed(test, program("KERB_TEST_CHROMEDRIVER", &["chromedriver"]))?;
        let port = free_port();
        let driver = Command::new(chromedriver)
            .arg(format!("--port={port}"))
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .process_group(0)
            .spawn()
            .expect("chromedriver starts");
        let profile = tempfile::tempdir().expect("a profile directory");
        let capabilities = json!({
            "goog:chromeOptions": {
                "binary": chromium,
                "args": [
                    "--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                    "--hide-scrollbars", "--force-device-scale-factor=1",
                    format!("--window-size={},{}", WINDOW.0, WINDOW.1),
                    format!("--user-data-dir={}", profile.path().display()),
                ],
            },
        });
        let url = format!("http://127.0.0.1:{port}");
        let started = Instant::now();
        let session = loop {
            match Session::new(&url, capabilities.clone()).await {
                Ok(session) => break session,
                // chromedriver takes a moment to listen.
                Err(_) if started.elapsed() < Duration::from_secs(20) => {
                    tokio::time::sleep(Duration::from_millis(100)).await
                }
                Err(e) => panic!("no WebDriver session at {url}: {e}"),
            }
        };
        Some(Browser {
            session,
            driver,
            _profile: profile,
        })
    }

    /// Opens `url` and waits for the page's first view.
    pub(crate) async fn open(&self, url: &str) {
        self.session.goto(url).await.expect("navigate");
        self.wait(
            "document.getElementById('view')?.dataset.page",
            "the dashboard",
        )
        .await;
    }

    /// The value of the JavaScript expression `expr` in the page.
    pub(crate) async fn js(&self, expr: &str) -> Value {
        self.session
            .execute(&format!("return {expr};"))
            .await
            .unwrap_or_else(|e| panic!("{expr}: {e}"))
    }

    /// Waits (up to 60 s) until `expr` is truthy in the page, and returns its value.
    pub(crate) async fn wait(&self, expr: &str, what: &str) -> Value {
        self.wait_for(expr, what, Duration::from_secs(60)).await
    }

    /// Waits up to `timeout` until `expr` is truthy in the page.
    pub(crate) async fn wait_for(&self, expr: &str, what: &str, timeout: Duration) -> Value {
        let started = Instant::now();
        loop {
            let value = self.js(expr).await;
            let truthy = !matches!(&value, Value::Null | Value::Bool(false))
                && value != json!(0)
                && value != json!("");
            if truthy {
                return value;
            }
            assert!(started.elapsed() < timeout, "waited {timeout:?} for {what}");
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    /// Clicks the element `css` names; found again if the page redrew it meanwhile (the job
    /// page rewrites its header as the job moves on).
    pub(crate) async fn click(&self, css: &str) {
        for _ in 0..20 {
            let element = self.element(css).await;
            match self.session.click(&element).await {
                Err(e) if e.code == "stale element reference" => continue,
                clicked => return clicked.unwrap_or_else(|e| panic!("click {css}: {e}")),
            }
        }
        panic!("{css} was redrawn under every click");
    }

    /// Types `text` into the element `css` names, after clearing it.
    pub(crate) async fn type_into(&self, css: &str, text: &str) {
        let element = self.element(css).await;
        self.session.clear(&element).await.expect("clear");
        self.session.send_keys(&element, text).await.expect("type");
    }

    /// Accepts the page's `confirm()`.
    pub(crate) async fn accept(&self) {
        self.session
            .accept_alert()
            .await
            .expect("a dialog to accept");
    }

    /// The element `css` names, once it is there (up to 30 s).
    pub(crate) async fn element(&self, css: &str) -> String {
        let started = Instant::now();
        loop {
            match self.session.find(css).await {
                Ok(element) => return element,
                Err(e) if started.elapsed() > Duration::from_secs(30) => {
                    panic!("no element {css}: {e}")
                }
                Err(_) => tokio::time::sleep(Duration::from_millis(50)).await,
            }
        }
    }

    /// Saves the viewport as `<KERB_DASHBOARD_SCREENSHOTS>/<name>.png`, when that is set
    /// (`docs/dashboard/` is made this way).
    pub(crate) async fn screenshot(&self, name: &str) {
        let Some(dir) = std::env::var_os("KERB_DASHBOARD_SCREENSHOTS") else {
            return;
        };
        // Let the last frame's drawing land before taking the picture.
        tokio::time::sleep(Duration::from_millis(300)).await;
        let png = self.session.screenshot().await.expect("a screenshot");
        let path = Path::new(&dir).join(format!("{name}.png"));
        std::fs::write(&path, png).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    }

    /// Ends the session, then chromedriver.
    pub(crate) async fn close(self) {
        self.session.close().await;
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        // The whole group: chromedriver and the browser it started, also after a panic.
        let group = -(self.driver.id() as libc::pid_t);
        // SAFETY: kill(2) with a negative pid signals the process group we created.
        unsafe { libc::kill(group, libc::SIGKILL) };
        let _ = self.driver.wait();
    }
}
