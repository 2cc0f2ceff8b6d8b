//! Validation of configuration values, shared by every table of the crate: the
//! error that names the key, and the checks (positive, symmetric positive
//! definite, distinct) with the formatting of the offending value.

use nalgebra::{Matrix3, Vector3};

/// A configuration value that cannot be used; the message names the key.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ConfigError {
    #[error("{field} must be finite, got {value}")]
    NotFinite { field: String, value: String },
    #[error("{field} must be positive, got {value}")]
    NotPositive { field: String, value: f64 },
    #[error("{field} must be symmetric positive definite, got {value}")]
    NotPositiveDefinite { field: String, value: String },
    #[error("{field} must have distinct entries, got {value}")]
    NotDistinct { field: String, value: String },
    #[error("{field} {message}")]
    Invalid { field: String, message: String },
}

/// `[1, 1, 1.1]`.
pub(crate) fn fmt_vec(v: &[f64]) -> String {
    let items: Vec<String> = v.iter().map(|x| x.to_string()).collect();
    format!("[{}]", items.join(", "))
}

/// `[[a, b, c], [d, e, f], [g, h, i]]` (rows).
pub(crate) fn fmt_matrix(m: &Matrix3<f64>) -> String {
    let rows: Vec<String> = (0..3)
        .map(|i| fmt_vec(&[m[(i, 0)], m[(i, 1)], m[(i, 2)]]))
        .collect();
    format!("[{}]", rows.join(", "))
}

pub(crate) fn validate_positive(field: &str, x: f64) -> Result<f64, ConfigError> {
    if x.is_finite() && x > 0.0 {
        Ok(x)
    } else {
        Err(ConfigError::NotPositive {
            field: field.to_string(),
            value: x,
        })
    }
}

/// Finite, symmetric (to 1e-12 relative) and positive definite (Cholesky).
pub(crate) fn validate_spd(field: &str, m: &Matrix3<f64>) -> Result<(), ConfigError> {
    let bad = || ConfigError::NotPositiveDefinite {
        field: field.to_string(),
        value: fmt_matrix(m),
    };
    if !m.iter().all(|x| x.is_finite()) {
        return Err(ConfigError::NotFinite {
            field: field.to_string(),
            value: fmt_matrix(m),
        });
    }
    if (m - m.transpose()).amax() > 1e-12 * m.amax() || m.cholesky().is_none() {
        return Err(bad());
    }
    Ok(())
}

/// Entries finite, positive and pairwise distinct (Theorem 4).
pub(crate) fn validate_distinct_positive(field: &str, k: &[f64]) -> Result<(), ConfigError> {
    if !k.iter().all(|x| x.is_finite() && *x > 0.0) {
        return Err(ConfigError::Invalid {
            field: field.to_string(),
            message: format!("must be positive, got {}", fmt_vec(k)),
        });
    }
    let scale = k.iter().fold(0.0_f64, |a, &x| a.max(x));
    for i in 0..k.len() {
        for j in i + 1..k.len() {
            if (k[i] - k[j]).abs() <= 1e-9 * scale {
                return Err(ConfigError::NotDistinct {
                    field: field.to_string(),
                    value: fmt_vec(k),
                });
            }
        }
    }
    Ok(())
}

/// A diagonal gain from a config 3-vector: every entry finite and positive.
pub(crate) fn diagonal_gain(field: &str, v: [f64; 3]) -> Result<Matrix3<f64>, ConfigError> {
    if !v.iter().all(|x| x.is_finite()) {
        return Err(ConfigError::NotFinite {
            field: field.to_string(),
            value: fmt_vec(&v),
        });
    }
    if !v.iter().all(|x| *x > 0.0) {
        return Err(ConfigError::NotPositiveDefinite {
            field: field.to_string(),
            value: fmt_vec(&v),
        });
    }
    Ok(Matrix3::from_diagonal(&Vector3::from(v)))
}
