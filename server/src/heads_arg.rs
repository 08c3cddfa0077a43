//! The `L:H,L:H` notation for (layer, head) lists on the command line.

/// Parses `21:12,16:1,14:1` into `[(21, 12), (16, 1), (14, 1)]`.
pub fn parse_heads(text: &str) -> Result<Vec<(usize, usize)>, String> {
    text.split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|pair| {
            let (l, h) = pair
                .split_once(':')
                .ok_or_else(|| format!("`{pair}` is not LAYER:HEAD"))?;
            let num = |s: &str| {
                s.trim()
                    .parse::<usize>()
                    .map_err(|_| format!("`{pair}`: `{s}` is not a non-negative integer"))
            };
            Ok((num(l)?, num(h)?))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::parse_heads;

    #[test]
    fn parses_lists_and_names_bad_pairs() {
        assert_eq!(parse_heads("21:12,16:1, 14:1").unwrap(), vec![(21, 12), (16, 1), (14, 1)]);
        assert!(parse_heads("").unwrap().is_empty());
        assert!(parse_heads("21-12").unwrap_err().contains("21-12"));
        assert!(parse_heads("a:1").unwrap_err().contains("`a`"));
    }
}
