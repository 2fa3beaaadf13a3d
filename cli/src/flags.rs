//! Value parsers for numeric flags: every size given on the command line is checked against the
//! engine's stated limits (`worldtokens_loader::limits`) when the flags are parsed, before anything
//! is allocated from it.

/// A count in `min..=max`, with a message that names the bounds.
pub fn in_range(min: usize, max: usize) -> impl Fn(&str) -> Result<usize, String> + Clone + Send + Sync + 'static {
    move |s: &str| {
        let v: usize = s.trim().parse().map_err(|_| format!("`{s}` is not a whole number"))?;
        if v < min || v > max {
            return Err(format!("{v} is outside {min}..={max}, the range this engine accepts (docs/RELIABILITY.md)"));
        }
        Ok(v)
    }
}

/// A count of at most `max`.
pub fn at_most(max: usize) -> impl Fn(&str) -> Result<usize, String> + Clone + Send + Sync + 'static {
    in_range(0, max)
}

/// An image size `WxH`, each side positive, within the engine's image limits.
pub fn image_size(s: &str) -> Result<(usize, usize), String> {
    let (w, h) = s.split_once(['x', 'X']).ok_or_else(|| format!("`{s}` is not WxH (e.g. 224x224)"))?;
    let p = |v: &str| v.trim().parse::<usize>().map_err(|_| format!("`{s}` is not WxH (e.g. 224x224)"));
    let (w, h) = (p(w)?, p(h)?);
    if w == 0 || h == 0 {
        return Err("the image size must be positive".into());
    }
    worldtokens_loader::limits::check_image_size("the image size", w, h).map_err(|e| match e {
        worldtokens_loader::LoadError::Config(m) => m,
        other => other.to_string(),
    })?;
    Ok((w, h))
}
