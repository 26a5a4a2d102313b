//! Every unknown key of a TOML file, each with its file, line, column and dotted key. The
//! allowed keys of a table are the fields of the serde struct that reads it, taken from the
//! struct itself, so the check cannot drift from the parser.

use serde::de::{self, Deserialize, Visitor};

use crate::{line_col, ConfigError};

/// The field names a `#[derive(Deserialize)]` struct accepts (kebab-case as it renames them).
pub fn fields_of<'de, T: Deserialize<'de>>() -> &'static [&'static str] {
    struct Probe(Option<&'static [&'static str]>);
    #[derive(Debug)]
    struct Found;
    impl std::fmt::Display for Found {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.write_str("fields found")
        }
    }
    impl std::error::Error for Found {}
    impl de::Error for Found {
        fn custom<M: std::fmt::Display>(_: M) -> Self {
            Found
        }
    }
    impl<'de> de::Deserializer<'de> for &mut Probe {
        type Error = Found;
        fn deserialize_any<V: Visitor<'de>>(self, _: V) -> Result<V::Value, Found> {
            Err(Found)
        }
        fn deserialize_struct<V: Visitor<'de>>(
            self,
            _: &'static str,
            fields: &'static [&'static str],
            _: V,
        ) -> Result<V::Value, Found> {
            self.0 = Some(fields);
            Err(Found)
        }
        serde::forward_to_deserialize_any! {
            bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 f32 f64 char str string bytes byte_buf
            option unit unit_struct newtype_struct seq tuple tuple_struct map enum identifier
            ignored_any
        }
    }
    let mut p = Probe(None);
    let _ = T::deserialize(&mut p);
    p.0.unwrap_or(&[])
}

/// Allowed keys per table: the table's dotted path (`""` for the top level; an array of
/// tables by its name, e.g. `terrain.cell`) and its keys. Tables not listed are not checked
/// (their own reader reports what it refuses).
pub type Tables<'a> = &'a [(&'a str, &'a [&'a str])];

/// Every key of `src` that its table does not allow, in file order. Empty when the file does
/// not parse (the parser's own error says why).
pub fn unknown_keys(src: &str, file: &str, tables: Tables<'_>) -> Vec<ConfigError> {
    let Ok(doc) = toml::de::DeTable::parse(src) else {
        return Vec::new();
    };
    let mut out = Vec::new();
    walk(src, file, "", doc.get_ref(), tables, &mut out);
    out.sort_by_key(|e| (e.line, e.column));
    out
}

/// [`unknown_keys`] as a check: every unknown key at once, or nothing.
pub fn check_keys(src: &str, file: &str, tables: Tables<'_>) -> Result<(), crate::ConfigErrors> {
    let unknown = unknown_keys(src, file, tables);
    if unknown.is_empty() {
        Ok(())
    } else {
        Err(crate::ConfigErrors(unknown))
    }
}

fn walk(
    src: &str,
    file: &str,
    path: &str,
    table: &toml::de::DeTable<'_>,
    tables: Tables<'_>,
    out: &mut Vec<ConfigError>,
) {
    let allowed = tables.iter().find(|(p, _)| *p == path).map(|(_, k)| *k);
    for (key, value) in table {
        let name = key.get_ref().as_ref();
        let full = if path.is_empty() { name.to_owned() } else { format!("{path}.{name}") };
        if let Some(allowed) = allowed {
            if !allowed.contains(&name) {
                let (line, column) = line_col(src, key.span().start);
                let mut known: Vec<&str> = allowed.to_vec();
                known.sort_unstable();
                out.push(ConfigError {
                    file: file.to_owned(),
                    line,
                    column,
                    key: full,
                    message: format!(
                        "unknown key; `{path_or_top}` takes {}",
                        known.join(", "),
                        path_or_top = if path.is_empty() { "the top level" } else { path }
                    ),
                });
                continue;
            }
        }
        match value.get_ref() {
            toml::de::DeValue::Table(t) => walk(src, file, &full, t, tables, out),
            toml::de::DeValue::Array(a) => {
                for v in a.iter() {
                    if let toml::de::DeValue::Table(t) = v.get_ref() {
                        walk(src, file, &full, t, tables, out);
                    }
                }
            }
            _ => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(serde::Deserialize)]
    #[serde(rename_all = "kebab-case")]
    #[allow(dead_code)]
    struct Gait {
        duty_factor: f64,
        speed_mm_s: f64,
        stroke_mm: f64,
    }

    #[test]
    fn the_fields_come_from_the_struct() {
        let f = fields_of::<Gait>();
        assert_eq!(f, ["duty-factor", "speed-mm-s", "stroke-mm"]);
    }

    #[test]
    fn every_unknown_key_is_named_with_its_table() {
        let src = "[gait]\nduty-facter = 0.8\nspeed-mm-s = 9.0\nstrok-mm = 500.0\n[[cell]]\nlegg = 2\n";
        let gait = fields_of::<Gait>();
        let e = unknown_keys(src, "s.toml", &[("", &["gait", "cell"]), ("gait", gait), ("cell", &["leg"])]);
        let t: Vec<String> = e.iter().map(|e| e.to_string()).collect();
        assert_eq!(e.len(), 3, "{t:?}");
        assert!(t[0].starts_with("s.toml:2:1: gait.duty-facter: unknown key"), "{t:?}");
        assert!(t[1].starts_with("s.toml:4:1: gait.strok-mm"), "{t:?}");
        assert!(t[2].starts_with("s.toml:6:1: cell.legg: unknown key; `cell` takes leg"), "{t:?}");
        assert!(check_keys(src, "s.toml", &[("gait", gait)]).is_err());
    }
}
