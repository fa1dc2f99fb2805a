"""A local word-level tokenizer for the prompts, with the action tokens as special tokens.

Trained with `tokenizers` on the run's own prompt corpus (no hub download), wrapped as a
`transformers.PreTrainedTokenizerFast` so it saves and loads with `save_pretrained` /
`from_pretrained` inside a checkpoint. Lowercased, whitespace + punctuation split, so the
word vocabulary of the instructions and the 8 direction phrases fits a few hundred ids.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from tokenizers import Tokenizer, models, normalizers, pre_tokenizers, trainers
from transformers import AutoTokenizer, PreTrainedTokenizerBase, PreTrainedTokenizerFast

from recoverfly.errors import CheckpointError
from recoverfly.policy.actions import ActionGrammar

PAD, BOS, EOS, UNK = "<pad>", "<s>", "</s>", "<unk>"
SPECIAL_TOKENS = (PAD, BOS, EOS, UNK)
ACTION_SUFFIX = "Action:"


def build_tokenizer(texts: Iterable[str], grammar: ActionGrammar | None, vocab_size: int) -> PreTrainedTokenizerFast:
    """Train a word-level tokenizer (at most `vocab_size` text ids incl. specials) + action tokens
    (none with `grammar=None`: `policy.action_tokens: reuse_tail` maps them onto the vocabulary)."""
    corpus = [t for t in texts if t] + [ACTION_SUFFIX]
    tok = Tokenizer(models.WordLevel(unk_token=UNK))
    tok.normalizer = normalizers.Sequence([normalizers.NFKC(), normalizers.Lowercase()])
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    trainer = trainers.WordLevelTrainer(vocab_size=vocab_size, min_frequency=1, special_tokens=list(SPECIAL_TOKENS))
    tok.train_from_iterator(corpus, trainer=trainer)
    fast = PreTrainedTokenizerFast(
        tokenizer_object=tok, pad_token=PAD, bos_token=BOS, eos_token=EOS, unk_token=UNK, padding_side="left",
    )
    if grammar is not None:
        add_action_tokens(fast, grammar)
    return fast


def add_action_tokens(tokenizer: PreTrainedTokenizerBase, grammar: ActionGrammar) -> None:
    """Register the grammar's bin and LAND tokens as additional special tokens (idempotent)."""
    new = [t for t in grammar.new_token_strings() if t not in tokenizer.get_vocab()]
    if new:
        tokenizer.add_special_tokens({"additional_special_tokens": new}, replace_extra_special_tokens=False)
    ensure_special_tokens(tokenizer)


def ensure_special_tokens(tokenizer: PreTrainedTokenizerBase) -> None:
    """PAD, BOS and EOS exist (added when a loaded tokenizer lacks one); padding on the left."""
    for name, value in (("pad_token", PAD), ("bos_token", BOS), ("eos_token", EOS)):
        if getattr(tokenizer, name) is None:
            tokenizer.add_special_tokens({name: value})
    tokenizer.padding_side = "left"


def tail_token_ids(tokenizer: PreTrainedTokenizerBase, count: int) -> list[int]:
    """`policy.action_tokens: reuse_tail`: the last `count` ordinary ids of the base vocabulary,
    from the end down (OpenVLA's rarely used tokens; special and added tokens are skipped)."""
    special = set(tokenizer.all_special_ids)
    ids = [i for i in range(tokenizer.vocab_size - 1, -1, -1) if i not in special][:count]
    if len(ids) < count:
        raise CheckpointError(f"policy.action_tokens = reuse_tail needs {count} ordinary tokens, the tokenizer has "
                              f"{len(ids)}; use policy.action_tokens=add")
    return ids


def bind_grammar(grammar: ActionGrammar, tokenizer: PreTrainedTokenizerBase, mode: str = "add") -> ActionGrammar:
    """The grammar speaking this tokenizer's ids (bins, LAND, then the tokenizer's EOS).

    `mode` is `policy.action_tokens`: `add` finds the grammar's own token strings, `reuse_tail`
    takes the tail of the vocabulary (see `tail_token_ids`)."""
    if mode == "reuse_tail":
        ids = tail_token_ids(tokenizer, grammar.num_actions - 1)
    else:
        ids = tokenizer.convert_tokens_to_ids(grammar.new_token_strings())
        unk = tokenizer.unk_token_id
        if any(i is None or (unk is not None and i == unk) for i in ids):
            raise CheckpointError("tokenizer lacks the action tokens; build it with build_tokenizer / add_action_tokens")
    return grammar.bind(list(ids) + [tokenizer.eos_token_id])


def load_tokenizer(directory: str | Path, grammar: ActionGrammar | None = None) -> PreTrainedTokenizerBase:
    """A saved tokenizer (checkpoint or local backbone dir); adds the action tokens if a grammar is given."""
    tok = AutoTokenizer.from_pretrained(str(directory), local_files_only=True)
    if grammar is not None:
        add_action_tokens(tok, grammar)
    ensure_special_tokens(tok)
    return tok
