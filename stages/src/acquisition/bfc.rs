//! The Labsphere BFC-450 matrix text format: a measured bispectral reradiation (Donaldson)
//! matrix, rows emission λ_o, columns excitation λ_i. See `stages/data/reradiation/SOURCE.md`.

#[derive(Debug, Clone, PartialEq)]
pub struct DonaldsonMatrix {
    pub sample: String,
    /// The `;` comment lines, in order (sample name, operator, instrument, date, time).
    pub comments: Vec<String>,
    pub emission_nm: Vec<f64>,
    pub excitation_nm: Vec<f64>,
    /// Row-major: `values[row * excitation_nm.len() + column]`.
    pub values: Vec<f64>,
}

#[derive(Debug, thiserror::Error, PartialEq)]
#[error("{file}, line {line}: {message}")]
pub struct BfcError {
    pub file: String,
    pub line: usize,
    pub message: String,
}

impl DonaldsonMatrix {
    pub fn get(&self, row: usize, column: usize) -> f64 {
        self.values[row * self.excitation_nm.len() + column]
    }
}

/// Parses BFC-450 matrix text; `file` names the source in errors.
pub fn parse(file: &str, text: &str) -> Result<DonaldsonMatrix, BfcError> {
    let err = |line: usize, message: String| BfcError { file: file.to_string(), line, message };
    let lines: Vec<(usize, &str)> = text.lines().enumerate().map(|(i, l)| (i + 1, l.trim())).collect();
    let mut rest = lines.iter().filter(|(_, l)| !l.is_empty());
    let (n, first) = rest.next().ok_or_else(|| err(1, "the file is empty".into()))?;
    if !first.starts_with("VEC_") {
        return Err(err(
            *n,
            format!("expected the BFC-450 signature `VEC_01 …`, found `{first}`: is this a BFC-450 matrix file?"),
        ));
    }
    let mut comments = vec![];
    let mut header = None;
    for (n, line) in rest.by_ref() {
        if let Some(comment) = line.strip_prefix(';') {
            comments.push(comment.trim().to_string());
        } else if line.chars().next().is_some_and(|c| c.is_ascii_digit()) {
            header = Some((*n, *line));
            break;
        }
    }
    let (header_line, header) =
        header.ok_or_else(|| err(lines.len(), "no header line `380 780 10 49 300 10` found".into()))?;
    let numbers = parse_numbers(header).map_err(|m| err(header_line, m))?;
    let [e_start, e_end, e_step, columns, x_start, x_step] = numbers[..] else {
        return Err(err(
            header_line,
            format!(
                "the header needs 6 numbers (emission start, end, step; columns; excitation start, step), found {}",
                numbers.len()
            ),
        ));
    };
    if e_step <= 0.0 || x_step <= 0.0 || columns < 1.0 || e_end < e_start {
        return Err(err(header_line, "the header describes an empty or decreasing wavelength range".into()));
    }
    let rows = ((e_end - e_start) / e_step).round() as usize + 1;
    let columns = columns as usize;
    let emission_nm: Vec<f64> = (0..rows).map(|r| e_start + e_step * r as f64).collect();
    let excitation_nm: Vec<f64> = (0..columns).map(|c| x_start + x_step * c as f64).collect();
    let (label_line, label) = rest.next().ok_or_else(|| err(header_line, "the file ends after the header".into()))?;
    let listed = parse_numbers(label.trim_start_matches("r:c:")).map_err(|m| err(*label_line, m))?;
    if !label.starts_with("r:c:") || listed != excitation_nm {
        return Err(err(
            *label_line,
            format!("expected `r:c:` and the {columns} excitation wavelengths the header describes"),
        ));
    }
    let mut values = Vec::with_capacity(rows * columns);
    for (row, expected_nm) in emission_nm.iter().enumerate() {
        let (n, line) =
            rest.next().ok_or_else(|| err(lines.len(), format!("the file ends after {row} of {rows} matrix rows")))?;
        let numbers = parse_numbers(line).map_err(|m| err(*n, m))?;
        if numbers.len() != columns + 1 {
            return Err(err(
                *n,
                format!(
                    "matrix row has {} values, expected the emission wavelength and {columns} values",
                    numbers.len()
                ),
            ));
        }
        if (numbers[0] - expected_nm).abs() > 1e-9 {
            return Err(err(*n, format!("row for {} nm where {expected_nm} nm was expected", numbers[0])));
        }
        if let Some(bad) = numbers[1..].iter().position(|v| !v.is_finite()) {
            return Err(err(*n, format!("value {} of the row is not finite", bad + 1)));
        }
        values.extend_from_slice(&numbers[1..]);
    }
    let sample = comments.get(1).or(comments.first()).cloned().unwrap_or_else(|| file.to_string());
    Ok(DonaldsonMatrix { sample, comments, emission_nm, excitation_nm, values })
}

fn parse_numbers(line: &str) -> Result<Vec<f64>, String> {
    line.split_whitespace()
        .map(|token| token.parse::<f64>().map_err(|_| format!("`{token}` is not a number")))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    const TEXTYELL: &str = include_str!("../../data/reradiation/TEXTYELL.BFC");

    #[test]
    fn parses_the_measured_textile_yellow() {
        let m = parse("TEXTYELL.BFC", TEXTYELL).unwrap();
        assert_eq!(m.emission_nm.len(), 41);
        assert_eq!(m.excitation_nm.len(), 49);
        assert_eq!((m.emission_nm[0], m.excitation_nm[0]), (380.0, 300.0));
        // The reflectance at 380 nm, as the dataset documents it (0.133).
        assert_eq!(m.get(0, 8), 0.133453);
        assert_eq!(m.sample, "textile_yellow");
    }

    #[test]
    fn malformed_files_name_the_line() {
        let short_row = TEXTYELL.replacen("\n390\t", "\n390\tx\t", 1);
        let e = parse("bad.BFC", &short_row).unwrap_err();
        assert_eq!((e.line, e.message.as_str()), (14, "`x` is not a number"));
        let truncated: String = TEXTYELL.lines().take(30).collect::<Vec<_>>().join("\n");
        let e = parse("cut.BFC", &truncated).unwrap_err();
        assert!(e.message.contains("ends after 18 of 41 matrix rows"), "{e}");
        let e = parse("x.txt", "hello\n").unwrap_err();
        assert!(e.message.contains("BFC-450 signature"), "{e}");
    }
}
