//! The two databases kerb keeps its state in, and the few places their SQL differs. Every
//! other statement is written once, in SQL both accept (`$1`-style parameters, which sqlx
//! binds by number on SQLite too).
//!
//! Time is one of those places. Every timestamp is set, and every lease compared, by the
//! database in the statement itself ([`Backend::now`]), never by the process that sends it: a
//! fleet's machines need not agree on the time, only on the database. PostgreSQL keeps them
//! as `timestamptz` on its own clock; SQLite, one file used by processes on one machine, keeps
//! fixed-width UTC text (`YYYY-MM-DDTHH:MM:SS.mmmZ`) from that machine's clock. Either way the
//! store reads them back as that text ([`Backend::columns`]), so callers see one format.

use super::StoreError;
use sqlx::migrate::Migrator;

/// SQLite's migrations.
static SQLITE_MIGRATIONS: Migrator = sqlx::migrate!("../../migrations/sqlite");
/// PostgreSQL's migrations.
static POSTGRES_MIGRATIONS: Migrator = sqlx::migrate!("../../migrations/postgres");

/// Which database a URL names.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    /// One file, the embedded default (`sqlite://path`).
    Sqlite,
    /// A server shared by a fleet of workers (`postgres://…` or `postgresql://…`).
    Postgres,
}

impl Backend {
    /// The backend of a database URL, by its scheme.
    pub fn of_url(url: &str) -> Result<Backend, StoreError> {
        let scheme = url.split_once(':').map_or("", |(scheme, _)| scheme);
        match scheme {
            "sqlite" => Ok(Backend::Sqlite),
            "postgres" | "postgresql" => Ok(Backend::Postgres),
            _ => Err(StoreError::UnsupportedUrl(format!(
                "`{}` is not a database URL kerb knows: use sqlite://<path> or \
                 postgres://<user>@<host>/<database>",
                redacted(url)
            ))),
        }
    }

    /// The migrations of this backend's schema.
    pub fn migrator(self) -> &'static Migrator {
        match self {
            Backend::Sqlite => &SQLITE_MIGRATIONS,
            Backend::Postgres => &POSTGRES_MIGRATIONS,
        }
    }

    /// The value a new job's `seq` takes: PostgreSQL draws it from the column's sequence, so
    /// concurrent submissions never collide; SQLite serialises writers, so the next number is
    /// safe to compute in the statement.
    pub fn next_seq(self) -> &'static str {
        match self {
            Backend::Sqlite => "(SELECT COALESCE(MAX(seq), 0) + 1 FROM jobs)",
            Backend::Postgres => "DEFAULT",
        }
    }

    /// What the claim's row lookup adds so that concurrent claims pass over each other's
    /// rows instead of queueing on them. SQLite has one writer at a time, so needs none.
    pub fn skip_locked(self) -> &'static str {
        match self {
            Backend::Sqlite => "",
            Backend::Postgres => "FOR UPDATE SKIP LOCKED",
        }
    }

    /// The database's current time, as the timestamp columns hold it. PostgreSQL's `now()` is
    /// the transaction's start, so every timestamp one transaction writes is the same instant;
    /// SQLite's `'now'` is fixed for the length of one statement.
    pub fn now(self) -> &'static str {
        match self {
            Backend::Sqlite => "strftime('%Y-%m-%dT%H:%M:%fZ', 'now')",
            Backend::Postgres => "now()",
        }
    }

    /// The database's time `millis` milliseconds after [`Backend::now`]; `millis` is an SQL
    /// expression (a parameter such as `$2`, bound as an integer).
    pub fn later(self, millis: &str) -> String {
        match self {
            Backend::Sqlite => {
                format!("strftime('%Y-%m-%dT%H:%M:%fZ', 'now', ({millis} / 1000.0) || ' seconds')")
            }
            Backend::Postgres => format!("(now() + {millis} * interval '1 millisecond')"),
        }
    }

    /// A column list (`a, b, c`) for a `SELECT` or `RETURNING`, with every timestamp column
    /// read as the store's text format. Timestamp columns are the ones named `*_at`, and only
    /// they are (a test holds the schema to it). sqlx's `Any` driver decodes no `timestamptz`,
    /// so PostgreSQL formats them itself, in UTC whatever the session's time zone;
    /// milliseconds are truncated, which keeps text order the order in time.
    pub fn columns(self, list: &str) -> String {
        list.split(',')
            .map(str::trim)
            .map(|column| match self {
                Backend::Postgres if column.ends_with("_at") => format!(
                    "to_char({column} AT TIME ZONE 'UTC', 'YYYY-MM-DD\"T\"HH24:MI:SS.MS\"Z\"') \
                     AS {column}"
                ),
                _ => column.to_string(),
            })
            .collect::<Vec<_>>()
            .join(", ")
    }

    /// How a write transaction starts: SQLite takes the write lock at once (a deferred
    /// transaction that later writes can fail with `SQLITE_BUSY` instead of waiting);
    /// PostgreSQL locks rows as statements touch them.
    pub fn begin_write(self) -> &'static str {
        match self {
            Backend::Sqlite => "BEGIN IMMEDIATE",
            Backend::Postgres => "BEGIN",
        }
    }
}

/// A URL with its password replaced, fit for an error message or a log line.
pub fn redacted(url: &str) -> String {
    match url::Url::parse(url) {
        Ok(mut parsed) if parsed.password().is_some() => {
            let _ = parsed.set_password(Some("***"));
            parsed.to_string()
        }
        _ => url.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backends_by_scheme() {
        assert_eq!(Backend::of_url("sqlite://x.db").unwrap(), Backend::Sqlite);
        assert_eq!(
            Backend::of_url("postgres://u@h/db").unwrap(),
            Backend::Postgres
        );
        assert_eq!(
            Backend::of_url("postgresql://u@h/db").unwrap(),
            Backend::Postgres
        );
        let refused = Backend::of_url("mysql://u:secret@h/db").unwrap_err();
        let message = refused.to_string();
        assert!(
            message.contains("sqlite://") && !message.contains("secret"),
            "{message}"
        );
    }
}
