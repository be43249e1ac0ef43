//! The API's one error shape, `{"error": {"code", "message", "field"?}}`, and the JSON
//! extractor that makes even malformed bodies answer with it.

use crate::jobs::SubmissionError;
use crate::store::StoreError;
use axum::Json;
use axum::extract::FromRequest;
use axum::extract::rejection::JsonRejection;
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde::Serialize;

/// An API failure: a status, a stable code, a message, and the field at fault if any.
#[derive(Debug)]
pub struct ApiError {
    /// HTTP status.
    pub status: StatusCode,
    /// Stable machine-readable code.
    pub code: &'static str,
    /// Human-readable explanation.
    pub message: String,
    /// The request field at fault.
    pub field: Option<String>,
    /// What went wrong inside, for the log only.
    pub cause: Option<String>,
}

/// Set on a 500 response so the logging middleware reports the cause once.
#[derive(Clone, Debug)]
pub struct InternalCause(pub String);

impl ApiError {
    /// An error without a field.
    pub fn new(status: StatusCode, code: &'static str, message: impl Into<String>) -> Self {
        ApiError {
            status,
            code,
            message: message.into(),
            field: None,
            cause: None,
        }
    }

    /// Names the field at fault.
    pub fn with_field(mut self, field: impl Into<String>) -> Self {
        self.field = Some(field.into());
        self
    }

    /// 404 for an unknown resource.
    pub fn not_found(what: &str, id: &str) -> Self {
        Self::new(
            StatusCode::NOT_FOUND,
            "not_found",
            format!("no {what} `{id}`"),
        )
    }

    /// 409 for an action the job's state does not allow.
    pub fn invalid_state(message: impl Into<String>) -> Self {
        Self::new(StatusCode::CONFLICT, "invalid_state", message)
    }

    /// 400 for a bad query parameter.
    pub fn bad_query(field: &str, message: impl Into<String>) -> Self {
        Self::new(StatusCode::BAD_REQUEST, "invalid_query", message).with_field(field)
    }

    /// 500; the cause goes to the log (once, by middleware), the client gets a generic message.
    pub fn internal(cause: impl std::fmt::Display) -> Self {
        ApiError {
            cause: Some(cause.to_string()),
            ..Self::new(
                StatusCode::INTERNAL_SERVER_ERROR,
                "internal",
                "internal error",
            )
        }
    }
}

impl std::fmt::Display for ApiError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} ({}): {}", self.status, self.code, self.message)
    }
}

/// The JSON body of an error response: `{"error": {"code", "message", "field"?}}`.
#[derive(Debug, Serialize)]
pub struct ErrorBody<'a> {
    error: ErrorDetail<'a>,
}

/// What went wrong, in [`ErrorBody`].
#[derive(Debug, Serialize)]
struct ErrorDetail<'a> {
    code: &'a str,
    message: &'a str,
    #[serde(skip_serializing_if = "Option::is_none")]
    field: Option<&'a str>,
}

/// The JSON body of an error response.
pub fn error_body<'a>(code: &'a str, message: &'a str, field: Option<&'a str>) -> ErrorBody<'a> {
    ErrorBody {
        error: ErrorDetail {
            code,
            message,
            field,
        },
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let body = error_body(self.code, &self.message, self.field.as_deref());
        let mut response = (self.status, Json(body)).into_response();
        if let Some(cause) = self.cause {
            response.extensions_mut().insert(InternalCause(cause));
        }
        response
    }
}

impl From<StoreError> for ApiError {
    /// A database out of reach is the service not being ready (503, as `/readyz` says
    /// too), which a client may retry; anything else is an internal error.
    fn from(e: StoreError) -> Self {
        if e.is_transient() {
            ApiError::new(
                StatusCode::SERVICE_UNAVAILABLE,
                "not_ready",
                format!("the database is unreachable: {e}"),
            )
        } else {
            ApiError::internal(e)
        }
    }
}

impl From<SubmissionError> for ApiError {
    fn from(e: SubmissionError) -> Self {
        let code = match &e {
            SubmissionError::NotAnObject => "invalid_body",
            SubmissionError::UnknownField(_) => "unknown_field",
            SubmissionError::Invalid { .. } => "invalid_field",
            SubmissionError::Hyperparameter(kerb_agent::run::ConfigError::UnknownField {
                ..
            }) => "unknown_hyperparameter",
            SubmissionError::Hyperparameter(_) => "invalid_hyperparameter",
        };
        let field = e.field().map(str::to_string);
        ApiError {
            status: StatusCode::UNPROCESSABLE_ENTITY,
            code,
            message: e.to_string(),
            field,
            cause: None,
        }
    }
}

impl From<JsonRejection> for ApiError {
    fn from(rejection: JsonRejection) -> Self {
        let (status, code) = match &rejection {
            JsonRejection::MissingJsonContentType(_) => {
                (StatusCode::UNSUPPORTED_MEDIA_TYPE, "unsupported_media_type")
            }
            JsonRejection::BytesRejection(_)
                if rejection.status() == StatusCode::PAYLOAD_TOO_LARGE =>
            {
                (StatusCode::PAYLOAD_TOO_LARGE, "payload_too_large")
            }
            _ => (StatusCode::BAD_REQUEST, "malformed_json"),
        };
        ApiError::new(status, code, rejection.body_text())
    }
}

/// `axum::Json`, but rejections answer with [`ApiError`].
#[derive(Debug, FromRequest)]
#[from_request(via(axum::Json), rejection(ApiError))]
pub struct ApiJson<T>(pub T);

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn submission_errors_map_to_422_with_field() {
        let e: ApiError = SubmissionError::UnknownField("x".into()).into();
        assert_eq!(
            (e.status, e.code, e.field.as_deref()),
            (StatusCode::UNPROCESSABLE_ENTITY, "unknown_field", Some("x"))
        );
        let body =
            serde_json::to_value(error_body(e.code, &e.message, e.field.as_deref())).unwrap();
        assert_eq!(body["error"]["field"], "x");
    }
}
