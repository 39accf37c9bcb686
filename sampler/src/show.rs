//! How `ptpdata sample --show` writes a window: its frame rows in compact form and its pad masks,
//! so that padding at an episode's edges reads at a glance.

/// A pad mask as `0`s and `1`s (`1`: padded), one per position.
pub fn pad_mask(m: &[bool]) -> String {
    m.iter().map(|&p| if p { '1' } else { '0' }).collect()
}

/// Frame rows in compact form: a row repeated (padding) as `ROWxN`, consecutive rows as
/// `FIRST..=LAST`, others as they are: `0x3 1..=3 7x2` for `[0, 0, 0, 1, 2, 3, 7, 7]`.
pub fn rows(rows: &[u64]) -> String {
    let mut out: Vec<String> = Vec::new();
    let mut i = 0;
    while i < rows.len() {
        let mut j = i;
        while j + 1 < rows.len() && rows[j + 1] == rows[j] {
            j += 1;
        }
        let mut k = j;
        while k + 1 < rows.len() && rows[k + 1] == rows[k] + 1 {
            k += 1;
        }
        out.push(match (j > i, k > j) {
            (true, _) => format!("{}x{}", rows[i], j - i + 1),
            (false, true) => format!("{}..={}", rows[i], rows[k]),
            (false, false) => rows[i].to_string(),
        });
        i = if j > i { j + 1 } else { k + 1 };
    }
    out.join(" ")
}

#[cfg(test)]
mod tests {
    #[test]
    fn rows_are_compact() {
        assert_eq!(super::rows(&[0, 0, 0, 1, 2, 3, 7, 7]), "0x3 1..=3 7x2");
        assert_eq!(super::rows(&[4, 6]), "4 6");
        assert_eq!(super::pad_mask(&[true, false, false]), "100");
    }
}
