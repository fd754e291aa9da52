// A small, strict JSON reader and writer (RFC 8259), so the bridge needs no third-party package
// and behaves the same in Unity and under Mono. Unity's JsonUtility cannot do dictionaries,
// nullable fields or tagged unions, which the wire protocol is made of.
//
// Strict on purpose: integers stay exact 64-bit values (times are nanoseconds since the epoch,
// which a double cannot hold), and anything RFC 8259 does not allow is an error with a position,
// never a guess.
using System;
using System.Collections;
using System.Collections.Generic;
using System.Globalization;
using System.Text;

namespace SeanTogether.Json
{
    public enum JsonKind { Null, Bool, Integer, Number, String, Array, Object }

    public sealed class JsonException : Exception
    {
        public int Position { get; }

        public JsonException(string message, int position = -1)
            : base(position >= 0 ? message + " (at character " + position + ")" : message)
        {
            Position = position;
        }
    }

    /// <summary>An object's members in the order they were read or added; keys are unique.</summary>
    public sealed class JsonObject : IEnumerable<KeyValuePair<string, JsonValue>>
    {
        private readonly List<KeyValuePair<string, JsonValue>> _members = new List<KeyValuePair<string, JsonValue>>();
        private readonly Dictionary<string, JsonValue> _index = new Dictionary<string, JsonValue>(StringComparer.Ordinal);

        public int Count { get { return _members.Count; } }

        /// <summary>The member's value, or null when there is no such member.</summary>
        public JsonValue this[string key]
        {
            get { JsonValue value; return _index.TryGetValue(key, out value) ? value : null; }
        }

        public bool ContainsKey(string key) { return _index.ContainsKey(key); }

        public bool TryAdd(string key, JsonValue value)
        {
            if (key == null) throw new ArgumentNullException("key");
            if (_index.ContainsKey(key)) return false;
            _index.Add(key, value ?? JsonValue.Null);
            _members.Add(new KeyValuePair<string, JsonValue>(key, value ?? JsonValue.Null));
            return true;
        }

        public IEnumerator<KeyValuePair<string, JsonValue>> GetEnumerator() { return _members.GetEnumerator(); }
        IEnumerator IEnumerable.GetEnumerator() { return GetEnumerator(); }
    }

    /// <summary>One parsed JSON value. Integers without fraction or exponent are kept as long.</summary>
    public sealed class JsonValue
    {
        public static readonly JsonValue Null = new JsonValue(JsonKind.Null);
        public static readonly JsonValue True = new JsonValue(JsonKind.Bool) { _bool = true };
        public static readonly JsonValue False = new JsonValue(JsonKind.Bool) { _bool = false };

        private bool _bool;
        private long _long;
        private double _double;
        private string _string;
        private List<JsonValue> _array;
        private JsonObject _object;

        public JsonKind Kind { get; }

        private JsonValue(JsonKind kind) { Kind = kind; }

        public static JsonValue FromLong(long value) { return new JsonValue(JsonKind.Integer) { _long = value }; }
        public static JsonValue FromDouble(double value) { return new JsonValue(JsonKind.Number) { _double = value }; }
        public static JsonValue FromString(string value)
        {
            if (value == null) throw new ArgumentNullException("value");
            return new JsonValue(JsonKind.String) { _string = value };
        }
        public static JsonValue FromArray(List<JsonValue> items) { return new JsonValue(JsonKind.Array) { _array = items }; }
        public static JsonValue FromObject(JsonObject obj) { return new JsonValue(JsonKind.Object) { _object = obj }; }

        public bool IsNull { get { return Kind == JsonKind.Null; } }
        public bool IsNumber { get { return Kind == JsonKind.Integer || Kind == JsonKind.Number; } }

        public bool AsBool()
        {
            if (Kind != JsonKind.Bool) throw Mismatch("a boolean");
            return _bool;
        }

        public long AsLong()
        {
            if (Kind != JsonKind.Integer) throw Mismatch("an integer");
            return _long;
        }

        /// <summary>A number as double; an integer is converted (JSON does not tell 1 from 1.0).</summary>
        public double AsDouble()
        {
            if (Kind == JsonKind.Integer) return _long;
            if (Kind != JsonKind.Number) throw Mismatch("a number");
            return _double;
        }

        public string AsString()
        {
            if (Kind != JsonKind.String) throw Mismatch("a string");
            return _string;
        }

        public IList<JsonValue> AsArray()
        {
            if (Kind != JsonKind.Array) throw Mismatch("an array");
            return _array;
        }

        public JsonObject AsObject()
        {
            if (Kind != JsonKind.Object) throw Mismatch("an object");
            return _object;
        }

        private JsonException Mismatch(string expected)
        {
            return new JsonException("expected " + expected + ", got " + KindName(Kind));
        }

        internal static string KindName(JsonKind kind)
        {
            switch (kind)
            {
                case JsonKind.Null: return "null";
                case JsonKind.Bool: return "a boolean";
                case JsonKind.Integer: return "an integer";
                case JsonKind.Number: return "a number";
                case JsonKind.String: return "a string";
                case JsonKind.Array: return "an array";
                default: return "an object";
            }
        }

        /// <summary>This value as compact JSON text.</summary>
        public string ToJson()
        {
            var writer = new JsonWriter();
            writer.Value(this);
            return writer.ToString();
        }

        public override string ToString() { return ToJson(); }
    }

    public static class JsonParser
    {
        public const int DefaultMaxDepth = 64;

        /// <summary>Parse one JSON text; anything after the value but whitespace is an error.</summary>
        public static JsonValue Parse(string text, int maxDepth = DefaultMaxDepth)
        {
            if (text == null) throw new ArgumentNullException("text");
            var reader = new Reader(text, maxDepth);
            reader.SkipWhitespace();
            JsonValue value = reader.ReadValue(0);
            reader.SkipWhitespace();
            if (!reader.AtEnd) throw new JsonException("unexpected text after the JSON value", reader.Position);
            return value;
        }

        private sealed class Reader
        {
            private readonly string _s;
            private readonly int _maxDepth;
            private int _i;
            private readonly StringBuilder _sb = new StringBuilder();

            public Reader(string s, int maxDepth) { _s = s; _maxDepth = maxDepth; }

            public int Position { get { return _i; } }
            public bool AtEnd { get { return _i >= _s.Length; } }

            public void SkipWhitespace()
            {
                // RFC 8259 whitespace only: no BOM, no other Unicode spaces.
                while (_i < _s.Length)
                {
                    char c = _s[_i];
                    if (c == ' ' || c == '\t' || c == '\n' || c == '\r') _i++;
                    else break;
                }
            }

            public JsonValue ReadValue(int depth)
            {
                if (_i >= _s.Length) throw new JsonException("unexpected end of text", _i);
                char c = _s[_i];
                switch (c)
                {
                    case '{': return ReadObject(depth + 1);
                    case '[': return ReadArray(depth + 1);
                    case '"': return JsonValue.FromString(ReadString());
                    case 't': ExpectLiteral("true"); return JsonValue.True;
                    case 'f': ExpectLiteral("false"); return JsonValue.False;
                    case 'n': ExpectLiteral("null"); return JsonValue.Null;
                    default:
                        if (c == '-' || (c >= '0' && c <= '9')) return ReadNumber();
                        throw new JsonException("unexpected character '" + Printable(c) + "'", _i);
                }
            }

            private void ExpectLiteral(string literal)
            {
                if (string.CompareOrdinal(_s, _i, literal, 0, literal.Length) != 0)
                    throw new JsonException("invalid literal", _i);
                _i += literal.Length;
            }

            private JsonValue ReadObject(int depth)
            {
                if (depth > _maxDepth) throw new JsonException("nested deeper than " + _maxDepth, _i);
                _i++; // {
                var obj = new JsonObject();
                SkipWhitespace();
                if (_i < _s.Length && _s[_i] == '}') { _i++; return JsonValue.FromObject(obj); }
                while (true)
                {
                    SkipWhitespace();
                    if (_i >= _s.Length || _s[_i] != '"') throw new JsonException("expected a member name", _i);
                    int keyAt = _i;
                    string key = ReadString();
                    SkipWhitespace();
                    if (_i >= _s.Length || _s[_i] != ':') throw new JsonException("expected ':'", _i);
                    _i++;
                    SkipWhitespace();
                    JsonValue value = ReadValue(depth);
                    // Duplicate names are legal JSON but ambiguous; refuse rather than pick one.
                    if (!obj.TryAdd(key, value)) throw new JsonException("duplicate member '" + key + "'", keyAt);
                    SkipWhitespace();
                    if (_i >= _s.Length) throw new JsonException("unexpected end of text in an object", _i);
                    char c = _s[_i++];
                    if (c == '}') return JsonValue.FromObject(obj);
                    if (c != ',') throw new JsonException("expected ',' or '}'", _i - 1);
                }
            }

            private JsonValue ReadArray(int depth)
            {
                if (depth > _maxDepth) throw new JsonException("nested deeper than " + _maxDepth, _i);
                _i++; // [
                var items = new List<JsonValue>();
                SkipWhitespace();
                if (_i < _s.Length && _s[_i] == ']') { _i++; return JsonValue.FromArray(items); }
                while (true)
                {
                    SkipWhitespace();
                    items.Add(ReadValue(depth));
                    SkipWhitespace();
                    if (_i >= _s.Length) throw new JsonException("unexpected end of text in an array", _i);
                    char c = _s[_i++];
                    if (c == ']') return JsonValue.FromArray(items);
                    if (c != ',') throw new JsonException("expected ',' or ']'", _i - 1);
                }
            }

            private string ReadString()
            {
                int start = ++_i; // past the opening quote
                // Fast path: no escapes.
                while (_i < _s.Length)
                {
                    char c = _s[_i];
                    if (c == '"') { string plain = _s.Substring(start, _i - start); _i++; CheckSurrogates(plain, start); return plain; }
                    if (c == '\\') break;
                    if (c < 0x20) throw new JsonException("unescaped control character in a string", _i);
                    _i++;
                }
                _sb.Length = 0;
                _sb.Append(_s, start, _i - start);
                while (true)
                {
                    if (_i >= _s.Length) throw new JsonException("unterminated string", start - 1);
                    char c = _s[_i++];
                    if (c == '"') break;
                    if (c < 0x20) throw new JsonException("unescaped control character in a string", _i - 1);
                    if (c != '\\') { _sb.Append(c); continue; }
                    if (_i >= _s.Length) throw new JsonException("unterminated escape", _i);
                    char e = _s[_i++];
                    switch (e)
                    {
                        case '"': _sb.Append('"'); break;
                        case '\\': _sb.Append('\\'); break;
                        case '/': _sb.Append('/'); break;
                        case 'b': _sb.Append('\b'); break;
                        case 'f': _sb.Append('\f'); break;
                        case 'n': _sb.Append('\n'); break;
                        case 'r': _sb.Append('\r'); break;
                        case 't': _sb.Append('\t'); break;
                        case 'u': _sb.Append(ReadHex4()); break;
                        default: throw new JsonException("invalid escape '\\" + Printable(e) + "'", _i - 2);
                    }
                }
                string result = _sb.ToString();
                CheckSurrogates(result, start);
                return result;
            }

            private char ReadHex4()
            {
                if (_i + 4 > _s.Length) throw new JsonException("truncated \\u escape", _i);
                int value = 0;
                for (int k = 0; k < 4; k++)
                {
                    char h = _s[_i++];
                    int d;
                    if (h >= '0' && h <= '9') d = h - '0';
                    else if (h >= 'a' && h <= 'f') d = h - 'a' + 10;
                    else if (h >= 'A' && h <= 'F') d = h - 'A' + 10;
                    else throw new JsonException("invalid hex digit in \\u escape", _i - 1);
                    value = value * 16 + d;
                }
                return (char)value;
            }

            // A lone surrogate is not a Unicode character: it cannot be sent on as UTF-8.
            private static void CheckSurrogates(string s, int at)
            {
                for (int k = 0; k < s.Length; k++)
                {
                    char c = s[k];
                    if (char.IsHighSurrogate(c))
                    {
                        if (k + 1 < s.Length && char.IsLowSurrogate(s[k + 1])) { k++; continue; }
                        throw new JsonException("unpaired surrogate in a string", at);
                    }
                    if (char.IsLowSurrogate(c)) throw new JsonException("unpaired surrogate in a string", at);
                }
            }

            private JsonValue ReadNumber()
            {
                int start = _i;
                if (_s[_i] == '-') _i++;
                if (_i >= _s.Length) throw new JsonException("truncated number", start);
                if (_s[_i] == '0')
                {
                    _i++;
                    if (_i < _s.Length && _s[_i] >= '0' && _s[_i] <= '9')
                        throw new JsonException("leading zero in a number", start);
                }
                else if (_s[_i] >= '1' && _s[_i] <= '9')
                {
                    while (_i < _s.Length && _s[_i] >= '0' && _s[_i] <= '9') _i++;
                }
                else throw new JsonException("invalid number", start);
                bool integral = true;
                if (_i < _s.Length && _s[_i] == '.')
                {
                    integral = false;
                    _i++;
                    int digits = _i;
                    while (_i < _s.Length && _s[_i] >= '0' && _s[_i] <= '9') _i++;
                    if (_i == digits) throw new JsonException("a number needs digits after '.'", start);
                }
                if (_i < _s.Length && (_s[_i] == 'e' || _s[_i] == 'E'))
                {
                    integral = false;
                    _i++;
                    if (_i < _s.Length && (_s[_i] == '+' || _s[_i] == '-')) _i++;
                    int digits = _i;
                    while (_i < _s.Length && _s[_i] >= '0' && _s[_i] <= '9') _i++;
                    if (_i == digits) throw new JsonException("a number needs digits in its exponent", start);
                }
                string token = _s.Substring(start, _i - start);
                if (integral)
                {
                    long l;
                    if (long.TryParse(token, NumberStyles.AllowLeadingSign, CultureInfo.InvariantCulture, out l))
                        return JsonValue.FromLong(l);
                    // Lossless or nothing: an integer beyond 64 bits is not silently rounded.
                    throw new JsonException("integer out of the 64-bit range", start);
                }
                double d;
                // Out of range: Mono and .NET Framework throw, .NET Core returns infinity.
                if (!double.TryParse(token, NumberStyles.AllowLeadingSign | NumberStyles.AllowDecimalPoint |
                                     NumberStyles.AllowExponent, CultureInfo.InvariantCulture, out d) || double.IsInfinity(d))
                    throw new JsonException("number out of the double range", start);
                return JsonValue.FromDouble(d);
            }

            private static string Printable(char c)
            {
                return c < 0x20 || c > 0x7e ? "\\u" + ((int)c).ToString("x4") : c.ToString();
            }
        }
    }

    /// <summary>Writes compact JSON. Misuse (a value where a name is due, NaN, an unclosed
    /// container) throws, so a bug cannot put invalid JSON on the wire.</summary>
    public sealed class JsonWriter
    {
        private readonly StringBuilder _sb;
        // Per open container: true for an object. _count[k] members or items written so far.
        private readonly List<bool> _isObject = new List<bool>();
        private readonly List<int> _count = new List<int>();
        private bool _nameWritten;
        private bool _done;

        public JsonWriter(int capacity = 256) { _sb = new StringBuilder(capacity); }

        public JsonWriter BeginObject() { BeforeValue(); _sb.Append('{'); Push(true); return this; }
        public JsonWriter EndObject() { Pop(true); _sb.Append('}'); AfterValue(); return this; }
        public JsonWriter BeginArray() { BeforeValue(); _sb.Append('['); Push(false); return this; }
        public JsonWriter EndArray() { Pop(false); _sb.Append(']'); AfterValue(); return this; }

        public JsonWriter Name(string name)
        {
            if (_isObject.Count == 0 || !_isObject[_isObject.Count - 1] || _nameWritten)
                throw new InvalidOperationException("a member name is only allowed directly inside an object");
            int top = _count.Count - 1;
            if (_count[top] > 0) _sb.Append(',');
            _count[top]++;
            WriteString(name);
            _sb.Append(':');
            _nameWritten = true;
            return this;
        }

        public JsonWriter String(string value)
        {
            if (value == null) return Null();
            BeforeValue(); WriteString(value); AfterValue(); return this;
        }

        public JsonWriter Number(long value)
        {
            BeforeValue(); _sb.Append(value.ToString(CultureInfo.InvariantCulture)); AfterValue(); return this;
        }

        public JsonWriter Number(int value) { return Number((long)value); }

        public JsonWriter Number(double value)
        {
            if (double.IsNaN(value) || double.IsInfinity(value))
                throw new ArgumentException("JSON has no NaN or infinity", "value");
            BeforeValue(); _sb.Append(FormatDouble(value)); AfterValue(); return this;
        }

        /// <summary>A float written with the fewest digits that read back as the same float
        /// (0.1f is "0.1", not 0.100000001490116).</summary>
        public JsonWriter Number(float value)
        {
            if (float.IsNaN(value) || float.IsInfinity(value))
                throw new ArgumentException("JSON has no NaN or infinity", "value");
            BeforeValue(); _sb.Append(FormatFloat(value)); AfterValue(); return this;
        }

        public JsonWriter Bool(bool value) { BeforeValue(); _sb.Append(value ? "true" : "false"); AfterValue(); return this; }
        public JsonWriter Null() { BeforeValue(); _sb.Append("null"); AfterValue(); return this; }

        /// <summary>Insert already-encoded JSON (trusted: produced by this writer) as one value.</summary>
        public JsonWriter Raw(string json)
        {
            if (string.IsNullOrEmpty(json)) throw new ArgumentException("empty JSON", "json");
            BeforeValue(); _sb.Append(json); AfterValue(); return this;
        }

        public JsonWriter Value(JsonValue value)
        {
            if (value == null) return Null();
            switch (value.Kind)
            {
                case JsonKind.Null: return Null();
                case JsonKind.Bool: return Bool(value.AsBool());
                case JsonKind.Integer: return Number(value.AsLong());
                case JsonKind.Number: return Number(value.AsDouble());
                case JsonKind.String: return String(value.AsString());
                case JsonKind.Array:
                    BeginArray();
                    foreach (JsonValue item in value.AsArray()) Value(item);
                    return EndArray();
                default:
                    BeginObject();
                    foreach (KeyValuePair<string, JsonValue> member in value.AsObject()) { Name(member.Key); Value(member.Value); }
                    return EndObject();
            }
        }

        public override string ToString()
        {
            if (!_done || _isObject.Count != 0) throw new InvalidOperationException("the JSON value is not complete");
            return _sb.ToString();
        }

        private void Push(bool isObject) { _isObject.Add(isObject); _count.Add(0); }

        private void Pop(bool isObject)
        {
            int top = _isObject.Count - 1;
            if (top < 0 || _isObject[top] != isObject) throw new InvalidOperationException("mismatched end of " + (isObject ? "object" : "array"));
            if (_nameWritten) throw new InvalidOperationException("a member name without a value");
            _isObject.RemoveAt(top);
            _count.RemoveAt(top);
        }

        private void BeforeValue()
        {
            if (_isObject.Count == 0)
            {
                if (_done) throw new InvalidOperationException("only one top-level value");
                return;
            }
            int top = _isObject.Count - 1;
            if (_isObject[top])
            {
                if (!_nameWritten) throw new InvalidOperationException("a value inside an object needs a name first");
                _nameWritten = false;
                return;
            }
            if (_count[top] > 0) _sb.Append(',');
            _count[top]++;
        }

        private void AfterValue() { if (_isObject.Count == 0) _done = true; }

        private void WriteString(string s)
        {
            _sb.Append('"');
            for (int k = 0; k < s.Length; k++)
            {
                char c = s[k];
                switch (c)
                {
                    case '"': _sb.Append("\\\""); break;
                    case '\\': _sb.Append("\\\\"); break;
                    case '\n': _sb.Append("\\n"); break;
                    case '\r': _sb.Append("\\r"); break;
                    case '\t': _sb.Append("\\t"); break;
                    case '\b': _sb.Append("\\b"); break;
                    case '\f': _sb.Append("\\f"); break;
                    default:
                        if (c < 0x20)
                        {
                            _sb.Append("\\u").Append(((int)c).ToString("x4", CultureInfo.InvariantCulture));
                        }
                        else if (char.IsHighSurrogate(c) && k + 1 < s.Length && char.IsLowSurrogate(s[k + 1]))
                        {
                            _sb.Append(c).Append(s[k + 1]);
                            k++;
                        }
                        else if (char.IsSurrogate(c))
                        {
                            throw new ArgumentException("unpaired surrogate in a string");
                        }
                        else _sb.Append(c);
                        break;
                }
            }
            _sb.Append('"');
        }

        // "R" is the shortest round-trip form on Mono and .NET Core; older .NET Framework runtimes
        // occasionally get it wrong, so check and fall back to 17 significant digits.
        internal static string FormatDouble(double value)
        {
            string s = value.ToString("R", CultureInfo.InvariantCulture);
            if (double.Parse(s, CultureInfo.InvariantCulture) != value)
                s = value.ToString("G17", CultureInfo.InvariantCulture);
            return s;
        }

        internal static string FormatFloat(float value)
        {
            string s = value.ToString("R", CultureInfo.InvariantCulture);
            if (float.Parse(s, CultureInfo.InvariantCulture) != value)
                s = value.ToString("G9", CultureInfo.InvariantCulture);
            return s;
        }
    }
}
