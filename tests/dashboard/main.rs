//! The dashboard in a real browser: headless Chromium driven over WebDriver (chromedriver)
//! against a real server on a loopback port with a fresh SQLite store, running real training
//! and evaluation jobs.
//!
//! Needs `chromium` and `chromedriver` on `PATH` (Debian: `apt-get install chromium
//! chromium-driver`), or `KERB_TEST_CHROMIUM` / `KERB_TEST_CHROMEDRIVER`; without them each
//! test says so on stderr and passes, unless `KERB_REQUIRE_SERVICES` is set (as `.ci/run`
//! sets it), when it fails. `KERB_DASHBOARD_SCREENSHOTS=docs/dashboard` saves a picture of
//! each page there.

#[allow(dead_code)]
#[path = "../common/fleet_http.rs"]
mod fleet_http;
#[allow(dead_code)]
#[path = "../api/helpers.rs"]
mod helpers;

mod browser;
mod pages;
mod webdriver;
