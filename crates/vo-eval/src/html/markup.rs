//! HTML building blocks of the report page: escaping, base64 data URIs, tables, figures, and
//! the page's own CSS and self-check script (inline: the page must open with no network).

use std::fmt::Write as _;

/// `s` with the five HTML-special characters escaped (text and attribute values).
pub fn escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            c => out.push(c),
        }
    }
    out
}

/// Standard base64 (RFC 4648, padded): what a `data:` URI carries.
pub fn base64(bytes: &[u8]) -> String {
    const ABC: &[u8; 64] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789+/";
    let mut out = String::with_capacity(bytes.len().div_ceil(3) * 4);
    for chunk in bytes.chunks(3) {
        let b = [
            chunk[0],
            *chunk.get(1).unwrap_or(&0),
            *chunk.get(2).unwrap_or(&0),
        ];
        let n = ((b[0] as u32) << 16) | ((b[1] as u32) << 8) | (b[2] as u32);
        for k in 0..4 {
            if k <= chunk.len() {
                out.push(ABC[((n >> (18 - 6 * k)) & 63) as usize] as char);
            } else {
                out.push('=');
            }
        }
    }
    out
}

/// An `<img>` of PNG bytes as a data URI.
pub fn png_img(png: &[u8], alt: &str) -> String {
    format!(
        "<img alt=\"{}\" src=\"data:image/png;base64,{}\">",
        escape(alt),
        base64(png)
    )
}

/// A table with a header row; cells are escaped.
pub fn table(header: &[&str], rows: &[Vec<String>]) -> String {
    let mut s = String::from("<table><thead><tr>");
    for h in header {
        let _ = write!(s, "<th>{}</th>", escape(h));
    }
    s.push_str("</tr></thead><tbody>");
    for r in rows {
        s.push_str("<tr>");
        for c in r {
            let _ = write!(s, "<td>{}</td>", escape(c));
        }
        s.push_str("</tr>");
    }
    s.push_str("</tbody></table>\n");
    s
}

/// A `<section>` with an id (the self-check lists them) and a heading.
pub fn section(id: &str, heading: &str, body: &str) -> String {
    format!(
        "<section id=\"{id}\">\n<h2>{}</h2>\n{body}</section>\n",
        escape(heading)
    )
}

/// A paragraph of escaped text.
pub fn para(text: &str) -> String {
    format!("<p>{}</p>\n", escape(text))
}

/// The page's style: readable on screen and in a screenshot, figures scale to the column.
pub const CSS: &str = "\
body{font-family:sans-serif;max-width:1200px;margin:0 auto;padding:0 16px 48px;color:#222}\
h1{font-size:1.6em;margin:18px 0 4px}h2{border-bottom:1px solid #ccc;padding-bottom:4px;margin-top:32px}\
table{border-collapse:collapse;margin:8px 0;font-size:.92em}\
td,th{border:1px solid #ddd;padding:3px 8px;text-align:left;vertical-align:top}\
th{background:#f3f3f3}pre{background:#f7f7f7;padding:8px;overflow-x:auto;font-size:.85em}\
.figs{display:flex;flex-wrap:wrap;gap:12px}.figs>*{flex:1 1 480px;min-width:0}\
svg,img{max-width:100%;height:auto;display:block}.note{color:#666;font-size:.9em}\
.curves .log{display:none}#log-toggle:checked~.curves .log{display:block}\
#log-toggle:checked~.curves .linear{display:none}";

/// Records script errors, `console.error` calls, undecoded images and the sections present
/// into `body[data-vo-check]` once the page has loaded, so a headless browser's DOM dump shows
/// whether the page rendered (the e2e test reads it).
pub const SELF_CHECK_JS: &str = "\
window.__voErrors=[];\
window.addEventListener('error',function(e){window.__voErrors.push(String(e.message||e.type))},true);\
(function(){var ce=console.error;console.error=function(){window.__voErrors.push(\
Array.prototype.join.call(arguments,' '));return ce.apply(console,arguments)}})();\
window.addEventListener('load',function(){var im=Array.prototype.slice.call(document.images);\
var bad=im.filter(function(i){return !(i.complete&&i.naturalWidth>0)}).map(function(i){return i.alt});\
var sec=Array.prototype.map.call(document.querySelectorAll('section[id]'),function(s){return s.id});\
document.body.setAttribute('data-vo-check',JSON.stringify({errors:window.__voErrors,\
images:im.length,svgs:document.querySelectorAll('svg').length,undecoded:bad,sections:sec}))});";

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn base64_matches_rfc_4648_vectors_and_escape_covers_specials() {
        // RFC 4648 §10 test vectors.
        for (i, o) in [
            ("", ""),
            ("f", "Zg=="),
            ("fo", "Zm8="),
            ("foo", "Zm9v"),
            ("foob", "Zm9vYg=="),
            ("fooba", "Zm9vYmE="),
            ("foobar", "Zm9vYmFy"),
        ] {
            assert_eq!(base64(i.as_bytes()), o);
        }
        assert_eq!(
            escape("<a href=\"x\">&'</a>"),
            "&lt;a href=&quot;x&quot;&gt;&amp;&#39;&lt;/a&gt;"
        );
    }
}
