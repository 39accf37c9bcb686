//! Checks shared by the scene tests.

/// Panics unless `px` is an RGB frame of `side × side` with some contrast.
pub fn assert_rendered(name: &str, px: &[u8], side: usize) {
    assert_eq!(px.len(), side * side * 3, "{name}");
    let mean = px.iter().map(|&v| v as f64).sum::<f64>() / px.len() as f64;
    let var = px.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / px.len() as f64;
    assert!(
        var > 25.0,
        "{name}: nearly uniform image (mean {mean:.1}, var {var:.1})"
    );
}
