from recoverfly.config.sim import ActionRanges
from recoverfly.policy.actions import ActionGrammar
from recoverfly.policy.inputs import prompt_ids
from recoverfly.policy.tokenizer import bind_grammar, build_tokenizer, load_tokenizer
from recoverfly.sim.prompt import DIRECTION_PHRASES

from policy_fixtures import TEXTS

G = ActionGrammar(ActionRanges())


def test_vocab_limit_specials_and_action_tokens(tmp_path):
    tok = build_tokenizer(TEXTS, G, vocab_size=64)
    text_vocab = len(tok) - len(G.new_token_strings())
    assert text_vocab <= 64
    assert [tok.pad_token, tok.bos_token, tok.eos_token, tok.unk_token] == ["<pad>", "<s>", "</s>", "<unk>"]
    assert tok.padding_side == "left"
    b = bind_grammar(G, tok)
    assert b.eos_id == tok.eos_token_id and len(set(b.token_ids)) == 3 * G.n_bins + 2
    assert all(i >= text_vocab for i in b.token_ids[:-1])
    # action tokens are atomic special tokens
    assert tok.convert_tokens_to_ids(tok.tokenize("<act_yaw_049>")) == [b.bin_ids(2)[49]]


def test_lowercase_words_and_unknowns():
    tok = build_tokenizer(TEXTS, G, vocab_size=512)
    assert tok.tokenize("Fly FORWARD-right") == ["fly", "forward", "-", "right"]
    ids = tok("zebra Action:", add_special_tokens=False)["input_ids"]
    assert ids[0] == tok.unk_token_id and tok.unk_token_id not in ids[1:]
    for phrase in DIRECTION_PHRASES:
        assert tok.unk_token_id not in tok(phrase, add_special_tokens=False)["input_ids"]


def test_save_load_round_trip(tmp_path):
    tok = build_tokenizer(TEXTS, G, vocab_size=512)
    tok.save_pretrained(str(tmp_path))
    back = load_tokenizer(tmp_path)
    text = "Fly to your right rear and find the target. The target is a large red bus. Action:"
    assert back(text)["input_ids"] == tok(text)["input_ids"]
    assert bind_grammar(G, back).token_ids == bind_grammar(G, tok).token_ids
    assert back.padding_side == "left"


def test_prompt_ids_are_remembered_per_tokenizer_and_follow_its_vocabulary():
    tok = build_tokenizer(TEXTS, G, vocab_size=512)
    prompt = "Fly to your right and find the zebra."
    fresh = [tok.bos_token_id] + tok(f"{prompt} Action:", add_special_tokens=False)["input_ids"]
    assert prompt_ids(tok, prompt) == fresh
    first = prompt_ids(tok, prompt)
    first.append(-1)  # the caller's list is its own
    assert prompt_ids(tok, prompt) == fresh
    assert tok.unk_token_id in fresh
    tok.add_special_tokens({"additional_special_tokens": ["zebra."]}, replace_extra_special_tokens=False)
    grown = prompt_ids(tok, prompt)  # a token added later: tokenised again, not the stale ids
    assert grown != fresh and tok.convert_tokens_to_ids("zebra.") in grown
    other = build_tokenizer(["fly zebra"], G, vocab_size=64)
    assert prompt_ids(other, prompt) == [other.bos_token_id] + other(f"{prompt} Action:", add_special_tokens=False)["input_ids"]
