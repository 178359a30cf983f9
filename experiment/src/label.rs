//! The keys of `results.json` and the tables are the words the flags take (`mqs`, `rf25`,
//! `owen-sobol`, `reissue`, `spatio-temporal`), whatever serde form the typed keys have of their own
//! (`Method` derives `Mqs`, `FaultModel` a map): results written before the types were used read
//! back, and the files keep their bytes. `#[serde(with = "label::as_label")]` on a typed field.

use gridlight_master::fault::FaultModel;
use gridlight_master::keys::{LostWork, Method, Reconstruction};
use gridlight_proto::settings::Sampler;

/// A key written as the word its flag takes.
pub trait Label: Sized {
    fn label(&self) -> String;
    fn parse(s: &str) -> Result<Self, String>;
}

impl Label for Method {
    fn label(&self) -> String {
        Method::label(self).into()
    }
    fn parse(s: &str) -> Result<Self, String> {
        Method::parse(s)
    }
}

impl Label for FaultModel {
    fn label(&self) -> String {
        FaultModel::label(self)
    }
    fn parse(s: &str) -> Result<Self, String> {
        FaultModel::parse(s)
    }
}

impl Label for LostWork {
    fn label(&self) -> String {
        LostWork::label(self).into()
    }
    fn parse(s: &str) -> Result<Self, String> {
        LostWork::parse(s)
    }
}

impl Label for Reconstruction {
    fn label(&self) -> String {
        Reconstruction::label(self).into()
    }
    fn parse(s: &str) -> Result<Self, String> {
        Reconstruction::parse(s)
    }
}

impl Label for Sampler {
    fn label(&self) -> String {
        Sampler::label(*self).into()
    }
    fn parse(s: &str) -> Result<Self, String> {
        Sampler::parse(s).map_err(|e| e.to_string())
    }
}

/// A run's `summary.json` names its reconstruction as text that older masters left empty: empty
/// reads as none, and writes back as empty.
impl<T: Label> Label for Option<T> {
    fn label(&self) -> String {
        self.as_ref().map(T::label).unwrap_or_default()
    }
    fn parse(s: &str) -> Result<Self, String> {
        if s.is_empty() {
            Ok(None)
        } else {
            T::parse(s).map(Some)
        }
    }
}

/// `v` as its label names it. A fault model's label rounds its rates to whole percents (`rf12.5` is
/// `rf13`): a result holds the model as named, so that a row made now and the same row read back from
/// `results.json` are the same row.
pub fn as_named<T: Label>(v: &T) -> T {
    T::parse(&v.label()).expect("a label parses back")
}

pub mod as_label {
    use serde::de::Error as _;
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<T: super::Label, S: Serializer>(v: &T, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(&v.label())
    }

    pub fn deserialize<'de, T: super::Label, D: Deserializer<'de>>(d: D) -> Result<T, D::Error> {
        T::parse(&String::deserialize(d)?).map_err(D::Error::custom)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(serde::Serialize, serde::Deserialize, Debug, PartialEq)]
    struct Keys {
        #[serde(with = "as_label")]
        method: Method,
        #[serde(with = "as_label")]
        faults: FaultModel,
        #[serde(with = "as_label")]
        sampler: Sampler,
        #[serde(with = "as_label")]
        lost_work: LostWork,
        #[serde(with = "as_label")]
        reconstruction: Option<Reconstruction>,
    }

    /// The words of the files written when these keys were strings, read and written back unchanged.
    #[test]
    fn keys_are_written_as_the_flags_words() {
        for text in [
            r#"{"method":"amqs","faults":"tf50","sampler":"owen-sobol","lost_work":"discard","reconstruction":"spatio-temporal"}"#,
            r#"{"method":"mqs","faults":"rf25","sampler":"independent","lost_work":"reissue","reconstruction":"nearest"}"#,
            r#"{"method":"etpf","faults":"tf10-90","sampler":"owen-sobol","lost_work":"reissue","reconstruction":""}"#,
        ] {
            let k: Keys = serde_json::from_str(text).unwrap();
            assert_eq!(serde_json::to_string(&k).unwrap(), text);
        }
        let k: Keys = serde_json::from_str(
            r#"{"method":"mqs","faults":"nf","sampler":"independent","lost_work":"reissue","reconstruction":"nearest"}"#,
        )
        .unwrap();
        assert_eq!(
            k,
            Keys {
                method: Method::Mqs,
                faults: FaultModel::None,
                sampler: Sampler::Independent,
                lost_work: LostWork::Reissue,
                reconstruction: Some(Reconstruction::Nearest),
            }
        );
        let odd = FaultModel::parse("rf12.5").unwrap();
        assert_eq!(as_named(&odd), FaultModel::parse("rf13").unwrap());
        assert_eq!(
            as_named(&FaultModel::parse("tf50").unwrap()),
            FaultModel::parse("tf25-75").unwrap()
        );
        let bad = r#"{"method":"fifo","faults":"nf","sampler":"independent","lost_work":"reissue","reconstruction":""}"#;
        let e = serde_json::from_str::<Keys>(bad).unwrap_err().to_string();
        assert!(e.contains("unknown method 'fifo'"), "{e}");
    }
}
