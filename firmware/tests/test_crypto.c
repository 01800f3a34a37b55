/* CRC-32 (zlib check value), SHA-256 (FIPS 180-4 examples) and HMAC-SHA256 (RFC 4231) vectors. */
#include "testutil.h"

#include <string.h>

static void check_digest(const uint8_t got[32], const char *hex, const char *what)
{
    uint8_t want[32];
    hex2bin(hex, want, sizeof want);
    CHECK(memcmp(got, want, 32) == 0, "%s", what);
}

int main(void)
{
    uint8_t d[32], key[131], big[1000];
    irhs_sha256_t s;
    int i;

    CHECK(irhs_crc32(0, "123456789", 9) == 0xCBF43926u, "crc32 check value");
    CHECK(irhs_crc32(0, "", 0) == 0u, "crc32 of nothing");
    CHECK(irhs_crc32(irhs_crc32(0, "1234", 4), "56789", 5) == 0xCBF43926u, "crc32 chaining");

    irhs_sha256("", 0, d);
    check_digest(d, "e3b0c44298fc1c149afbf4c8996fb92427ae41e4649b934ca495991b7852b855", "sha256 empty");
    irhs_sha256("abc", 3, d);
    check_digest(d, "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad", "sha256 abc");
    irhs_sha256("abcdbcdecdefdefgefghfghighijhijkijkljklmklmnlmnomnopnopq", 56, d);
    check_digest(d, "248d6a61d20638b8e5c026930c3e6039a33ce45964ff2167f6ecedd419db06c1", "sha256 448 bits");
    memset(big, 'a', sizeof big);
    irhs_sha256_init(&s);
    for (i = 0; i < 1000; i++)
        irhs_sha256_update(&s, big, sizeof big);
    irhs_sha256_final(&s, d);
    check_digest(d, "cdc76e5c9914fb9281a1c7e284d73e67f1809a48a497200e046d39ccc7112cd0", "sha256 1e6 x a");

    memset(key, 0x0b, 20);
    irhs_hmac_sha256(key, 20, "Hi There", 8, d);
    check_digest(d, "b0344c61d8db38535ca8afceaf0bf12b881dc200c9833da726e9376c2e32cff7", "rfc4231 case 1");
    irhs_hmac_sha256((const uint8_t *)"Jefe", 4, "what do ya want for nothing?", 28, d);
    check_digest(d, "5bdcc146bf60754e6a042426089575c75a003f089d2739839dec58b964ec3843", "rfc4231 case 2");
    memset(key, 0xaa, sizeof key);
    irhs_hmac_sha256(key, 131, "Test Using Larger Than Block-Size Key - Hash Key First", 54, d);
    check_digest(d, "60e431591ee0b67f0d8a26aacbf5b77f8e0bc6213728c5140546040f0ee37f54", "rfc4231 case 6");
    {
        const char *m = "This is a test using a larger than block-size key and a larger than block-size data."
                        " The key needs to be hashed before being used by the HMAC algorithm.";
        irhs_hmac_sha256(key, 131, m, strlen(m), d);
        check_digest(d, "9b09ffa71b942fcb27635fbcd5b0e944bfdc63644f0713938a7f51535c3a35e2", "rfc4231 case 7");
    }
    /* the PROTOCOL.md worked example: demo key, seed 00 01 .. 0f */
    for (i = 0; i < 16; i++)
        big[i] = (uint8_t)i;
    irhs_hmac_sha256((const uint8_t *)IRHS_DEMO_KEY, 32, big, 16, d);
    check_digest(d, "f7267b64d1af73d50398d4c1d66e25079aa94a4ccba62595e84fb17234d5251c", "demo key example");
    return test_summary("test_crypto");
}
