// embed.cpp: a C++17 host of ssr-gpu's C ABI (include/ssr_gpu.h). It reads frame bundles
// (safetensors files, io.md section 2) with the small parser below, runs them in the given order
// through one session and prints each frame's plan, as decimals and as exact hex floats.
//
//   cargo build --release && make -C examples/c
//   examples/c/embed WEIGHTS.safetensors FRAME1.safetensors [FRAME2.safetensors ...]
//
// Every bundle is checked (format, tensors, shapes, dtypes, offsets) before the engine starts, so
// a bad file fails in milliseconds, naming the file and what is wrong.

#include "ssr_gpu.h"

#include <cstdint>
#include <cstdio>
#include <cstring>
#include <fstream>
#include <stdexcept>
#include <string>
#include <utility>
#include <vector>

namespace {

// ---- JSON, just enough for a safetensors header -------------------------------------------------

struct Json {
    enum Kind { Null, Bool, Number, String, Array, Object } kind = Null;
    std::string text;  // String: the decoded value; Number: the literal
    std::vector<Json> items;
    std::vector<std::pair<std::string, Json>> members;

    const Json *find(const std::string &key) const {
        for (const auto &m : members)
            if (m.first == key) return &m.second;
        return nullptr;
    }
};

class JsonParser {
public:
    explicit JsonParser(const std::string &s) : s_(s) {}

    Json parse_document() {
        Json v = value(0);
        skip_space();
        if (pos_ != s_.size()) fail("unexpected text after the JSON value");
        return v;
    }

private:
    const std::string &s_;
    size_t pos_ = 0;

    [[noreturn]] void fail(const std::string &what) const {
        throw std::runtime_error("header JSON, byte " + std::to_string(pos_) + ": " + what);
    }
    void skip_space() {
        while (pos_ < s_.size() && (s_[pos_] == ' ' || s_[pos_] == '\t' || s_[pos_] == '\n' || s_[pos_] == '\r'))
            ++pos_;
    }
    bool eat(char c) {
        skip_space();
        if (pos_ < s_.size() && s_[pos_] == c) {
            ++pos_;
            return true;
        }
        return false;
    }
    void expect(char c) {
        if (!eat(c)) fail(std::string("expected '") + c + "'");
    }
    Json value(int depth) {
        if (depth > 32) fail("nested too deeply");
        skip_space();
        if (pos_ >= s_.size()) fail("unexpected end");
        char c = s_[pos_];
        Json v;
        if (c == '{') {
            ++pos_;
            v.kind = Json::Object;
            if (eat('}')) return v;
            do {
                skip_space();
                std::string key = string_literal();
                if (v.find(key)) fail("key \"" + key + "\" appears twice");
                expect(':');
                v.members.emplace_back(key, value(depth + 1));
            } while (eat(','));
            expect('}');
        } else if (c == '[') {
            ++pos_;
            v.kind = Json::Array;
            if (eat(']')) return v;
            do v.items.push_back(value(depth + 1));
            while (eat(','));
            expect(']');
        } else if (c == '"') {
            v.kind = Json::String;
            v.text = string_literal();
        } else if (c == '-' || (c >= '0' && c <= '9')) {
            v.kind = Json::Number;
            size_t start = pos_;
            while (pos_ < s_.size() && std::strchr("+-.eE0123456789", s_[pos_])) ++pos_;
            v.text = s_.substr(start, pos_ - start);
        } else if (s_.compare(pos_, 4, "true") == 0 || s_.compare(pos_, 4, "null") == 0) {
            v.kind = c == 't' ? Json::Bool : Json::Null;
            pos_ += 4;
        } else if (s_.compare(pos_, 5, "false") == 0) {
            v.kind = Json::Bool;
            pos_ += 5;
        } else {
            fail(std::string("unexpected character '") + c + "'");
        }
        return v;
    }
    unsigned hex4() {
        if (pos_ + 4 > s_.size()) fail("short \\u escape");
        unsigned u = 0;
        for (int i = 0; i < 4; ++i) {
            char h = s_[pos_++];
            u <<= 4;
            if (h >= '0' && h <= '9') u |= unsigned(h - '0');
            else if (h >= 'a' && h <= 'f') u |= unsigned(h - 'a' + 10);
            else if (h >= 'A' && h <= 'F') u |= unsigned(h - 'A' + 10);
            else fail("bad \\u escape");
        }
        return u;
    }
    std::string string_literal() {
        if (pos_ >= s_.size() || s_[pos_] != '"') fail("expected a string");
        ++pos_;
        std::string out;
        for (;;) {
            if (pos_ >= s_.size()) fail("unterminated string");
            char c = s_[pos_++];
            if (c == '"') return out;
            if (static_cast<unsigned char>(c) < 0x20) fail("control character in a string");
            if (c != '\\') {
                out += c;
                continue;
            }
            if (pos_ >= s_.size()) fail("unterminated escape");
            char e = s_[pos_++];
            switch (e) {
            case '"': case '\\': case '/': out += e; break;
            case 'b': out += '\b'; break;
            case 'f': out += '\f'; break;
            case 'n': out += '\n'; break;
            case 'r': out += '\r'; break;
            case 't': out += '\t'; break;
            case 'u': {
                unsigned cp = hex4();
                if (cp >= 0xD800 && cp <= 0xDBFF) {  // a surrogate pair
                    if (s_.compare(pos_, 2, "\\u") != 0) fail("lone surrogate in \\u escape");
                    pos_ += 2;
                    unsigned lo = hex4();
                    if (lo < 0xDC00 || lo > 0xDFFF) fail("bad surrogate pair in \\u escape");
                    cp = 0x10000 + ((cp - 0xD800) << 10) + (lo - 0xDC00);
                } else if (cp >= 0xDC00 && cp <= 0xDFFF) {
                    fail("lone surrogate in \\u escape");
                }
                // UTF-8 encoding of the code point.
                if (cp < 0x80) {
                    out += char(cp);
                } else if (cp < 0x800) {
                    out += char(0xC0 | (cp >> 6));
                    out += char(0x80 | (cp & 0x3F));
                } else if (cp < 0x10000) {
                    out += char(0xE0 | (cp >> 12));
                    out += char(0x80 | ((cp >> 6) & 0x3F));
                    out += char(0x80 | (cp & 0x3F));
                } else {
                    out += char(0xF0 | (cp >> 18));
                    out += char(0x80 | ((cp >> 12) & 0x3F));
                    out += char(0x80 | ((cp >> 6) & 0x3F));
                    out += char(0x80 | (cp & 0x3F));
                }
                break;
            }
            default: fail(std::string("bad escape '\\") + e + "'");
            }
        }
    }
};

// A JSON number that must be a non-negative integer (shapes, offsets).
uint64_t as_count(const Json &v, const std::string &what) {
    if (v.kind != Json::Number || v.text.empty() || v.text.size() > 19 ||
        v.text.find_first_not_of("0123456789") != std::string::npos)
        throw std::runtime_error(what + " is not a non-negative integer");
    return std::stoull(v.text);
}

// ---- Frame bundles (io.md section 2) -----------------------------------------------------------

struct TensorRef {
    std::string dtype;   // "F32" or "F64"
    uint64_t begin = 0;  // byte offsets from the start of the data section
    uint64_t end = 0;
};

// Where a bundle's four tensors are; made by index_bundle from the header alone.
struct BundleIndex {
    std::string path;
    uint64_t data_start = 0;  // 8 + header length
    TensorRef img, lidar2img, can_bus, command;
    bool has_token = false;
    std::string scene_token;
};

struct FrameData {
    std::vector<float> img;
    std::vector<double> lidar2img, can_bus;
    int command = -1;  // 0 right, 1 left, 2 straight
};

uint64_t read_u64_le(const unsigned char *b) {
    uint64_t v = 0;
    for (int i = 7; i >= 0; --i) v = (v << 8) | b[i];
    return v;
}

// The tensor `name` of `header`, checked: dtype one of `dtypes`, shape `shape`, offsets inside the
// data section and matching the size.
TensorRef tensor_ref(const Json &header, const char *name, const std::vector<uint64_t> &shape,
                     const std::vector<std::string> &dtypes, uint64_t data_len) {
    std::string t = std::string("tensor '") + name + "'";
    const Json *e = header.find(name);
    if (!e) throw std::runtime_error(t + " is missing");
    if (e->kind != Json::Object) throw std::runtime_error(t + ": its header entry is not an object");
    const Json *dt = e->find("dtype"), *sh = e->find("shape"), *off = e->find("data_offsets");
    if (!dt || dt->kind != Json::String) throw std::runtime_error(t + ": no dtype string");
    if (!sh || sh->kind != Json::Array) throw std::runtime_error(t + ": no shape array");
    if (!off || off->kind != Json::Array || off->items.size() != 2)
        throw std::runtime_error(t + ": no data_offsets [begin, end]");
    TensorRef r;
    r.dtype = dt->text;
    bool dtype_ok = false;
    std::string wanted;
    for (const auto &d : dtypes) {
        dtype_ok |= d == r.dtype;
        wanted += (wanted.empty() ? "" : " or ") + d;
    }
    if (!dtype_ok) throw std::runtime_error(t + " has dtype " + r.dtype + ", expected " + wanted);
    std::vector<uint64_t> got;
    for (const auto &d : sh->items) got.push_back(as_count(d, t + ": a shape entry"));
    if (got != shape) {
        auto str = [](const std::vector<uint64_t> &s) {
            std::string o = "[";
            for (size_t i = 0; i < s.size(); ++i) o += (i ? ", " : "") + std::to_string(s[i]);
            return o + "]";
        };
        throw std::runtime_error(t + " has shape " + str(got) + ", expected " + str(shape));
    }
    r.begin = as_count(off->items[0], t + ": data_offsets[0]");
    r.end = as_count(off->items[1], t + ": data_offsets[1]");
    uint64_t count = 1;
    for (uint64_t d : shape) count *= d;
    uint64_t bytes = count * (r.dtype == "F64" ? 8 : 4);
    if (r.begin > r.end || r.end > data_len || r.end - r.begin != bytes)
        throw std::runtime_error(t + ": data_offsets [" + std::to_string(r.begin) + ", " + std::to_string(r.end) +
                                 "] do not hold its " + std::to_string(bytes) + " bytes inside the " +
                                 std::to_string(data_len) + "-byte data section");
    return r;
}

BundleIndex index_bundle(const std::string &path) {
    std::ifstream f(path, std::ios::binary | std::ios::ate);
    if (!f) throw std::runtime_error("cannot open the file");
    const uint64_t size = static_cast<uint64_t>(f.tellg());
    f.seekg(0);
    unsigned char len_bytes[8];
    if (size < 8 || !f.read(reinterpret_cast<char *>(len_bytes), 8))
        throw std::runtime_error("not a safetensors file: shorter than its 8-byte header length");
    const uint64_t n = read_u64_le(len_bytes);
    if (n > size - 8 || n > (100u << 20))
        throw std::runtime_error("not a safetensors file: header length " + std::to_string(n) + " does not fit the " +
                                 std::to_string(size) + "-byte file");
    std::string text(static_cast<size_t>(n), '\0');
    if (!f.read(&text[0], static_cast<std::streamsize>(n))) throw std::runtime_error("cannot read the header");
    Json header = JsonParser(text).parse_document();
    if (header.kind != Json::Object) throw std::runtime_error("the header is not a JSON object");
    BundleIndex b;
    b.path = path;
    b.data_start = 8 + n;
    const uint64_t data_len = size - 8 - n;
    b.img = tensor_ref(header, "img", {6, 3, 384, 640}, {"F32"}, data_len);
    b.lidar2img = tensor_ref(header, "lidar2img", {6, 4, 4}, {"F32", "F64"}, data_len);
    b.can_bus = tensor_ref(header, "can_bus", {18}, {"F32", "F64"}, data_len);
    b.command = tensor_ref(header, "command", {3}, {"F32"}, data_len);
    if (const Json *meta = header.find("__metadata__")) {
        if (meta->kind != Json::Object) throw std::runtime_error("__metadata__ is not an object");
        if (const Json *tok = meta->find("scene_token")) {
            if (tok->kind != Json::String) throw std::runtime_error("metadata scene_token is not a string");
            b.has_token = true;
            b.scene_token = tok->text;
        }
    }
    return b;
}

std::vector<unsigned char> read_bytes(std::ifstream &f, uint64_t offset, const TensorRef &t) {
    std::vector<unsigned char> bytes(static_cast<size_t>(t.end - t.begin));
    f.seekg(static_cast<std::streamoff>(offset + t.begin));
    if (!f.read(reinterpret_cast<char *>(bytes.data()), static_cast<std::streamsize>(bytes.size())))
        throw std::runtime_error("cannot read the tensor data (file changed?)");
    return bytes;
}

// Little-endian F32 or F64 values as double (F32 -> double is exact), whatever the host's order.
std::vector<double> decode(const std::vector<unsigned char> &b, const std::string &dtype) {
    std::vector<double> out;
    const size_t w = dtype == "F64" ? 8 : 4;
    for (size_t i = 0; i + w <= b.size(); i += w) {
        uint64_t bits = 0;
        for (size_t k = w; k-- > 0;) bits = (bits << 8) | b[i + k];
        if (w == 8) {
            double d;
            std::memcpy(&d, &bits, 8);
            out.push_back(d);
        } else {
            uint32_t u = static_cast<uint32_t>(bits);
            float x;
            std::memcpy(&x, &u, 4);
            out.push_back(x);
        }
    }
    return out;
}

FrameData load_frame(const BundleIndex &b) {
    std::ifstream f(b.path, std::ios::binary);
    if (!f) throw std::runtime_error("cannot open the file");
    FrameData d;
    std::vector<double> img = decode(read_bytes(f, b.data_start, b.img), "F32");
    d.img.assign(img.begin(), img.end());  // exact: they were floats
    d.lidar2img = decode(read_bytes(f, b.data_start, b.lidar2img), b.lidar2img.dtype);
    d.can_bus = decode(read_bytes(f, b.data_start, b.can_bus), b.can_bus.dtype);
    std::vector<double> cmd = decode(read_bytes(f, b.data_start, b.command), "F32");
    int ones = 0, zeros = 0;
    for (int i = 0; i < 3; ++i) {
        if (cmd[i] == 1.0) {
            ++ones;
            d.command = i;
        } else if (cmd[i] == 0.0) {
            ++zeros;
        }
    }
    if (ones != 1 || zeros != 2)
        throw std::runtime_error("tensor 'command' is not one-hot: expected exactly one 1 and two 0s in "
                                 "[right, left, straight]");
    return d;
}

const char *const COMMAND_NAMES[3] = {"turn right", "turn left", "go straight"};

}  // namespace

int main(int argc, char **argv) {
    if (argc < 3) {
        std::fprintf(stderr, "usage: %s WEIGHTS.safetensors FRAME.safetensors [FRAME.safetensors ...]\n", argv[0]);
        return 2;
    }
    std::vector<BundleIndex> bundles;
    for (int i = 2; i < argc; ++i) {
        try {
            bundles.push_back(index_bundle(argv[i]));
        } catch (const std::exception &e) {
            std::fprintf(stderr, "error: frame bundle %s: %s\n", argv[i], e.what());
            return 1;
        }
    }

    std::fprintf(stderr, "ssr-gpu %s: opening %s\n", ssr_version(), argv[1]);
    SsrEngine *engine = nullptr;
    if (ssr_engine_new(argv[1], nullptr, &engine) != SSR_OK) {
        std::fprintf(stderr, "error: %s\n", ssr_last_error());
        return 1;
    }
    SsrSession *session = nullptr;
    if (ssr_session_new(engine, &session) != SSR_OK) {
        std::fprintf(stderr, "error: %s\n", ssr_last_error());
        ssr_engine_free(engine);
        return 1;
    }

    int status = 0;
    for (size_t i = 0; i < bundles.size() && status == 0; ++i) {
        const BundleIndex &b = bundles[i];
        FrameData d;
        try {
            d = load_frame(b);
        } catch (const std::exception &e) {
            std::fprintf(stderr, "error: frame bundle %s: %s\n", b.path.c_str(), e.what());
            status = 1;
            break;
        }
        // As `ssr-gpu infer`: a bundle without a scene_token continues the current scene (NULL;
        // io.md section 2), one with a token resets the history when the token changes.
        const char *token = b.has_token ? b.scene_token.c_str() : nullptr;
        float trajectory[6 * 2], trajectories[3 * 6 * 2];
        if (ssr_session_run(session, d.img.data(), d.lidar2img.data(), d.can_bus.data(), d.command, token,
                            trajectory, trajectories) != SSR_OK) {
            std::fprintf(stderr, "error: frame bundle %s: %s\n", b.path.c_str(), ssr_last_error());
            status = 1;
            break;
        }
        std::printf("frame %zu/%zu %s: scene_token \"%s\", command %d (%s)\n", i + 1, bundles.size(), b.path.c_str(),
                    token, d.command, COMMAND_NAMES[d.command]);
        // %a prints the float exactly (as a hex float), for comparing runs bit for bit.
        for (int t = 0; t < 6; ++t)
            std::printf("  trajectory step %d: x %.6f y %.6f (%a %a)\n", t + 1, trajectory[2 * t],
                        trajectory[2 * t + 1], trajectory[2 * t], trajectory[2 * t + 1]);
        for (int m = 0; m < 3; ++m) {
            std::printf("  trajectories mode %d:", m);
            for (int k = 0; k < 12; ++k) std::printf(" %a", trajectories[m * 12 + k]);
            std::printf("\n");
        }
        std::fflush(stdout);
    }
    ssr_session_free(session);
    ssr_engine_free(engine);
    return status;
}
