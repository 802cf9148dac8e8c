//! The formula syntax: a lexer, a recursive-descent parser that lowers into
//! negation normal form, and a printer whose output parses back to the same
//! formula.
//!
//! Grammar, loosest to tightest: `|`, `&`, `U` (right associative), the
//! unary `!` `F` `X`, then atoms `true`, `false`, propositions
//! `[A-Za-z_][A-Za-z0-9_]*` (other than `F X U G true false`) and
//! parenthesised formulas. The Unicode forms `◇ ○ ∧ ∨ ¬` are accepted too.
//!
//! `lex` is one loop over the characters with an arm per token (about 90
//! lines): split, the position it keeps for every error would travel
//! between functions.

use crate::error::{Error, Pos, Result};
use crate::formula::{Arena, FormulaId, Node};

/// How deeply a formula may nest (parentheses, unary operators, `U` chains).
pub const MAX_DEPTH: usize = 256;
/// How many tokens one formula may have.
pub const MAX_TOKENS: usize = 100_000;

#[derive(Clone, Debug, PartialEq)]
enum Tok {
    LParen,
    RParen,
    Not,
    And,
    Or,
    Eventually,
    Next,
    Until,
    Always,
    True,
    False,
    Ident(String),
    End,
}

impl Tok {
    fn describe(&self) -> String {
        match self {
            Tok::LParen => "'('".into(),
            Tok::RParen => "')'".into(),
            Tok::Not => "'!'".into(),
            Tok::And => "'&'".into(),
            Tok::Or => "'|'".into(),
            Tok::Eventually => "'F'".into(),
            Tok::Next => "'X'".into(),
            Tok::Until => "'U'".into(),
            Tok::Always => "'G'".into(),
            Tok::True => "'true'".into(),
            Tok::False => "'false'".into(),
            Tok::Ident(s) => format!("proposition '{s}'"),
            Tok::End => "end of formula".into(),
        }
    }
}

/// Whether `s` is a valid proposition name.
pub fn is_prop_name(s: &str) -> bool {
    let mut chars = s.chars();
    matches!(chars.next(), Some(c) if c.is_ascii_alphabetic() || c == '_')
        && chars.all(|c| c.is_ascii_alphanumeric() || c == '_')
        && !matches!(s, "F" | "X" | "U" | "G" | "true" | "false")
}

/// Tokens with their positions; `origin` is where `text` starts in its
/// file, so positions (and columns quoted in messages) are the file's.
fn lex(text: &str, origin: Pos) -> Result<Vec<(Tok, Pos)>> {
    let mut toks = Vec::new();
    let chars: Vec<char> = text.chars().collect();
    let (mut i, mut line, mut line_start) = (0, origin.line, 0);
    let at = |i: usize, line: usize, line_start: usize| Pos {
        line,
        col: i - line_start + if line == origin.line { origin.col } else { 1 },
    };
    while i < chars.len() {
        let c = chars[i];
        let pos = at(i, line, line_start);
        if toks.len() >= MAX_TOKENS {
            return Err(Error::syntax(
                pos,
                format!("formula too long: more than {MAX_TOKENS} tokens"),
            ));
        }
        let single = match c {
            '(' => Some(Tok::LParen),
            ')' => Some(Tok::RParen),
            '!' | '¬' | '~' => Some(Tok::Not),
            '∧' => Some(Tok::And),
            '∨' => Some(Tok::Or),
            '◇' | '◊' => Some(Tok::Eventually),
            '○' | '◯' => Some(Tok::Next),
            '□' => Some(Tok::Always),
            _ => None,
        };
        if let Some(t) = single {
            toks.push((t, pos));
            i += 1;
            continue;
        }
        match c {
            '\n' => {
                i += 1;
                line += 1;
                line_start = i;
            }
            c if c.is_whitespace() => i += 1,
            '&' | '|' => {
                // `&&` and `||` read as `&` and `|`.
                let doubled = chars.get(i + 1) == Some(&c);
                toks.push((if c == '&' { Tok::And } else { Tok::Or }, pos));
                i += if doubled { 2 } else { 1 };
            }
            '-' | '<' | '=' if matches!(chars.get(i + 1), Some('>' | '-' | '=')) => {
                return Err(Error::syntax(
                    pos,
                    "implication and equivalence are not supported: write '!a | b' for 'a -> b'",
                ));
            }
            c if c.is_ascii_alphabetic() || c == '_' => {
                let start = i;
                while i < chars.len() && (chars[i].is_ascii_alphanumeric() || chars[i] == '_') {
                    i += 1;
                }
                let word: String = chars[start..i].iter().collect();
                let tok = match word.as_str() {
                    "F" => Tok::Eventually,
                    "X" => Tok::Next,
                    "U" => Tok::Until,
                    "G" => Tok::Always,
                    "true" => Tok::True,
                    "false" => Tok::False,
                    _ => Tok::Ident(word),
                };
                toks.push((tok, pos));
            }
            c if c.is_ascii_digit() => {
                return Err(Error::syntax(
                    pos,
                    format!("unexpected '{c}': a proposition name starts with a letter or '_'"),
                ));
            }
            c => {
                let shown = if c.is_control() {
                    format!("control character U+{:04X}", c as u32)
                } else {
                    format!("character '{c}'")
                };
                return Err(Error::syntax(pos, format!("unexpected {shown}")));
            }
        }
    }
    toks.push((Tok::End, at(chars.len(), line, line_start)));
    Ok(toks)
}

/// The syntax tree as written, before lowering to negation normal form.
enum Ast {
    True,
    False,
    Prop(String, Pos),
    Not(Box<Ast>, Pos),
    /// Operands of a chain `a & b & …`, kept flat so that neither lowering
    /// nor normalising recurses or repeats once per operand.
    And(Vec<Ast>),
    Or(Vec<Ast>),
    Next(Box<Ast>),
    Eventually(Box<Ast>),
    Until(Box<Ast>, Box<Ast>),
}

struct Parser {
    toks: Vec<(Tok, Pos)>,
    at: usize,
    depth: usize,
}

impl Parser {
    fn peek(&self) -> &Tok {
        &self.toks[self.at].0
    }

    fn pos(&self) -> Pos {
        self.toks[self.at].1
    }

    fn bump(&mut self) -> (Tok, Pos) {
        let t = self.toks[self.at].clone();
        if self.at + 1 < self.toks.len() {
            self.at += 1;
        }
        t
    }

    fn descend(&mut self) -> Result<()> {
        self.depth += 1;
        if self.depth > MAX_DEPTH {
            return Err(Error::syntax(
                self.pos(),
                format!("formula nests deeper than {MAX_DEPTH} levels"),
            ));
        }
        Ok(())
    }

    fn or(&mut self) -> Result<Ast> {
        let mut operands = vec![self.and()?];
        while *self.peek() == Tok::Or {
            self.bump();
            operands.push(self.and()?);
        }
        Ok(if operands.len() == 1 {
            operands.pop().expect("one operand")
        } else {
            Ast::Or(operands)
        })
    }

    fn and(&mut self) -> Result<Ast> {
        let mut operands = vec![self.until()?];
        while *self.peek() == Tok::And {
            self.bump();
            operands.push(self.until()?);
        }
        Ok(if operands.len() == 1 {
            operands.pop().expect("one operand")
        } else {
            Ast::And(operands)
        })
    }

    fn until(&mut self) -> Result<Ast> {
        let lhs = self.unary()?;
        if *self.peek() != Tok::Until {
            return Ok(lhs);
        }
        self.bump();
        self.descend()?;
        let rhs = self.until()?;
        self.depth -= 1;
        Ok(Ast::Until(Box::new(lhs), Box::new(rhs)))
    }

    fn unary(&mut self) -> Result<Ast> {
        let (tok, pos) = self.bump();
        let ast = match tok {
            Tok::Not | Tok::Eventually | Tok::Next => {
                self.descend()?;
                let inner = Box::new(self.unary()?);
                self.depth -= 1;
                match tok {
                    Tok::Not => Ast::Not(inner, pos),
                    Tok::Eventually => Ast::Eventually(inner),
                    _ => Ast::Next(inner),
                }
            }
            Tok::Always => {
                return Err(Error::syntax(
                    pos,
                    "'G' is not co-safe: a task must be finishable",
                ));
            }
            Tok::True => Ast::True,
            Tok::False => Ast::False,
            Tok::Ident(name) => {
                if let Tok::Ident(next) = self.peek() {
                    let next = next.clone();
                    let hint = if matches!(next.as_str(), "R" | "W" | "M") {
                        format!(" ('{next}' is not co-safe; use 'U')")
                    } else {
                        String::new()
                    };
                    return Err(Error::syntax(
                        self.pos(),
                        format!(
                            "expected an operator after '{name}', found proposition '{next}'{hint}"
                        ),
                    ));
                }
                Ast::Prop(name, pos)
            }
            Tok::LParen => {
                self.descend()?;
                let inner = self.or()?;
                self.depth -= 1;
                match self.bump() {
                    (Tok::RParen, _) => inner,
                    (t, p) => {
                        return Err(Error::syntax(
                            p,
                            format!(
                                "expected ')' to close the '(' at column {}, found {}",
                                pos.col,
                                t.describe()
                            ),
                        ));
                    }
                }
            }
            Tok::RParen if self.at == 1 || self.toks[self.at - 2].0 == Tok::LParen => {
                return Err(Error::syntax(pos, "empty parentheses or unmatched ')'"));
            }
            t => {
                return Err(Error::syntax(
                    pos,
                    format!("expected a formula, found {}", t.describe()),
                ));
            }
        };
        Ok(ast)
    }
}

/// The propositions a formula's text names, each with the position of its
/// first use, in order of first use.
pub fn propositions(text: &str, origin: Pos) -> Result<Vec<(String, Pos)>> {
    let mut out: Vec<(String, Pos)> = Vec::new();
    for (tok, pos) in lex(text, origin)? {
        if let Tok::Ident(name) = tok
            && !out.iter().any(|(n, _)| *n == name)
        {
            out.push((name, pos));
        }
    }
    Ok(out)
}

/// Parses one formula into `arena`, in negation normal form. Errors carry
/// line 1 (or the line within `text`) and the column.
pub fn parse(arena: &mut Arena, text: &str) -> Result<FormulaId> {
    parse_at(arena, text, Pos { line: 1, col: 1 })
}

/// [`parse`] for a formula that starts at `origin` in its file.
pub fn parse_at(arena: &mut Arena, text: &str, origin: Pos) -> Result<FormulaId> {
    let toks = lex(text, origin)?;
    let mut p = Parser {
        toks,
        at: 0,
        depth: 0,
    };
    if *p.peek() == Tok::End {
        return Err(Error::syntax(p.pos(), "empty formula"));
    }
    let ast = p.or()?;
    match p.peek() {
        Tok::End => {}
        Tok::RParen => return Err(Error::syntax(p.pos(), "unmatched ')'")),
        t => {
            return Err(Error::syntax(
                p.pos(),
                format!("expected an operator or the end, found {}", t.describe()),
            ));
        }
    }
    lower(arena, &ast, None)
}

/// Lowers to negation normal form. `neg` is the position of the `!` in
/// force, if any.
fn lower(arena: &mut Arena, ast: &Ast, neg: Option<Pos>) -> Result<FormulaId> {
    let not_cosafe = |pos: Pos, what: &str, means: &str| {
        Error::syntax(
            pos,
            format!(
                "negated '{what}' is not co-safe: it means '{means}', which no finite run can finish"
            ),
        )
    };
    Ok(match ast {
        Ast::True if neg.is_some() => FormulaId::FALSE,
        Ast::True => FormulaId::TRUE,
        Ast::False if neg.is_some() => FormulaId::TRUE,
        Ast::False => FormulaId::FALSE,
        Ast::Prop(name, pos) => {
            let p = arena
                .intern_prop(name)
                .map_err(|e| Error::syntax(*pos, e.to_string()))?;
            if neg.is_some() {
                arena.not_prop(p)
            } else {
                arena.prop(p)
            }
        }
        Ast::Not(inner, pos) => lower(arena, inner, if neg.is_some() { None } else { Some(*pos) })?,
        Ast::And(operands) | Ast::Or(operands) => {
            let fs = operands
                .iter()
                .map(|o| lower(arena, o, neg))
                .collect::<Result<Vec<_>>>()?;
            // De Morgan under a negation.
            if matches!(ast, Ast::And(..)) == neg.is_none() {
                arena.and(fs)
            } else {
                arena.or(fs)
            }
        }
        // X is self-dual on infinite traces: !X φ = X !φ.
        Ast::Next(inner) => {
            let f = lower(arena, inner, neg)?;
            arena.next(f)
        }
        Ast::Eventually(inner) => {
            if let Some(p) = neg {
                return Err(not_cosafe(p, "F", "always not"));
            }
            let f = lower(arena, inner, None)?;
            arena.eventually(f)
        }
        Ast::Until(l, r) => {
            if let Some(p) = neg {
                return Err(not_cosafe(p, "U", "release"));
            }
            let l = lower(arena, l, None)?;
            let r = lower(arena, r, None)?;
            arena.until(l, r)
        }
    })
}

const PREC_OR: u8 = 0;
const PREC_AND: u8 = 1;
const PREC_UNTIL: u8 = 2;
const PREC_UNARY: u8 = 3;

/// Prints `f` so that [`parse`] reads it back to the same formula.
/// Operands of `&`/`|` are shown propositions first, then by size.
pub fn print(arena: &Arena, f: FormulaId) -> String {
    let mut out = String::new();
    write(arena, f, PREC_OR, &mut out);
    out
}

fn write(arena: &Arena, f: FormulaId, ctx: u8, out: &mut String) {
    let paren = |out: &mut String, open: bool, needed: bool| {
        if needed {
            out.push(if open { '(' } else { ')' });
        }
    };
    match arena.node(f) {
        Node::True => out.push_str("true"),
        Node::False => out.push_str("false"),
        Node::Prop(p) => out.push_str(arena.prop_name(*p)),
        Node::NotProp(p) => {
            out.push('!');
            out.push_str(arena.prop_name(*p));
        }
        Node::Next(a) => unary(arena, "X", *a, out),
        Node::Until(FormulaId::TRUE, b) => unary(arena, "F", *b, out),
        Node::Until(a, b) => {
            let needed = ctx > PREC_UNTIL;
            paren(out, true, needed);
            write(arena, *a, PREC_UNARY, out);
            out.push_str(" U ");
            write(arena, *b, PREC_UNTIL, out);
            paren(out, false, needed);
        }
        Node::And(cs) | Node::Or(cs) => {
            let is_and = matches!(arena.node(f), Node::And(_));
            let (prec, sep) = if is_and {
                (PREC_AND, " & ")
            } else {
                (PREC_OR, " | ")
            };
            let mut parts: Vec<(bool, usize, String)> = cs
                .iter()
                .map(|&c| {
                    let mut s = String::new();
                    write(arena, c, prec + 1, &mut s);
                    let atomic = matches!(arena.node(c), Node::Prop(_) | Node::NotProp(_));
                    (!atomic, arena.size(c), s)
                })
                .collect();
            parts.sort();
            let needed = ctx > prec;
            paren(out, true, needed);
            for (i, (_, _, s)) in parts.iter().enumerate() {
                if i > 0 {
                    out.push_str(sep);
                }
                out.push_str(s);
            }
            paren(out, false, needed);
        }
    }
}

fn unary(arena: &Arena, op: &str, a: FormulaId, out: &mut String) {
    out.push_str(op);
    let simple = matches!(
        arena.node(a),
        Node::True | Node::False | Node::Prop(_) | Node::NotProp(_) | Node::Next(_)
    ) || matches!(arena.node(a), Node::Until(FormulaId::TRUE, _));
    if simple {
        out.push(' ');
        write(arena, a, PREC_UNARY, out);
    } else {
        out.push('(');
        write(arena, a, PREC_OR, out);
        out.push(')');
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn roundtrip(text: &str) -> String {
        let mut ar = Arena::new();
        let f = parse(&mut ar, text).unwrap();
        print(&ar, f)
    }

    fn err(text: &str) -> String {
        let mut ar = Arena::new();
        parse(&mut ar, text).unwrap_err().to_string()
    }

    #[test]
    fn precedence_follows_the_grammar() {
        assert_eq!(roundtrip("F a & F b"), "F a & F b");
        assert_eq!(roundtrip("a | b & c"), "a | b & c");
        assert_eq!(roundtrip("(a | b) & c"), "c & (a | b)");
        assert_eq!(roundtrip("a U b U c"), "a U b U c");
        assert_eq!(roundtrip("(a U b) U c"), "(a U b) U c");
        assert_eq!(roundtrip("a & b U c"), "a & b U c");
        assert_eq!(roundtrip("F a U b"), "F a U b");
        assert_eq!(
            roundtrip("F(Kitchen & F(Water_Fountain & F Bedroom))"),
            "F(Kitchen & F(Water_Fountain & F Bedroom))"
        );
    }

    #[test]
    fn unicode_forms_are_accepted() {
        assert_eq!(roundtrip("◇(a ∧ ○ b) ∨ ¬c"), roundtrip("F(a & X b) | !c"));
    }

    #[test]
    fn negation_is_pushed_to_propositions() {
        assert_eq!(roundtrip("!(a & X b)"), "!a | X !b");
        assert_eq!(roundtrip("!!a"), "a");
        assert_eq!(roundtrip("!true"), "false");
        assert_eq!(roundtrip("!a U b"), "!a U b");
    }

    #[test]
    fn non_co_safe_formulas_are_rejected_with_a_column() {
        assert_eq!(
            err("a U G b"),
            "1:5: 'G' is not co-safe: a task must be finishable"
        );
        assert!(err("!F a").starts_with("1:1: negated 'F' is not co-safe"));
        assert!(err("b & !(a U c)").starts_with("1:5: negated 'U' is not co-safe"));
    }

    #[test]
    fn malformed_input_names_the_column() {
        assert_eq!(
            err("F(a & b"),
            "1:8: expected ')' to close the '(' at column 2, found end of formula"
        );
        assert_eq!(err("a & b)"), "1:6: unmatched ')'");
        assert_eq!(err("a % b"), "1:3: unexpected character '%'");
        assert_eq!(err(""), "1:1: empty formula");
        assert_eq!(err("a &"), "1:4: expected a formula, found end of formula");
        assert!(err("a -> b").starts_with("1:3: implication"));
        assert!(err("a R b").contains("not co-safe"));
    }

    #[test]
    fn deep_nesting_is_an_error_not_a_stack_overflow() {
        let deep = format!("{}a{}", "(".repeat(10_000), ")".repeat(10_000));
        assert!(err(&deep).contains("nests deeper"));
        let chain = vec!["a"; 5_000].join(" U ");
        assert!(err(&chain).contains("nests deeper"));
        let nots = format!("{}a", "!".repeat(5_000));
        assert!(err(&nots).contains("nests deeper"));
        // Long flat chains are fine, and not a recursion per operand.
        let chain = vec!["a"; 30_000].join(" & ");
        let mut ar = Arena::new();
        assert!(parse(&mut ar, &chain).is_ok());
        let chain = vec!["b"; 30_000].join(" | ");
        assert!(parse(&mut ar, &chain).is_ok());
        let wide = (0..5_000)
            .map(|i| format!("F p{}", i % 50))
            .collect::<Vec<_>>()
            .join(" & ");
        let mut ar = Arena::new();
        assert!(parse(&mut ar, &wide).is_ok());
    }
}
