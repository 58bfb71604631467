"""mkdocs hook: the docstrings are written with reST roles (``:math:`…```, ``:func:`…```)
and ``.. math::`` blocks, which mkdocstrings renders as literal text. After each page is
rendered, turn them into MathJax spans (pymdownx.arithmatex's generic markup) and plain
code."""

import html
import re

_BLOCK = re.compile(r"<p>\.\. math::</p>\s*<div class=\"highlight\"><pre><span></span><code>(.*?)</code></pre></div>",
                    re.DOTALL)
_INLINE = re.compile(r":math:<code>(.*?)</code>", re.DOTALL)
_ROLE = re.compile(r":(?:func|class|meth|mod|data|attr|obj):<code>(.*?)</code>", re.DOTALL)


def _tex(escaped: str) -> str:
    return html.escape(html.unescape(re.sub(r"<[^>]+>", "", escaped)), quote=False)


def on_page_content(content, page, config, files):
    content = _BLOCK.sub(lambda m: f'<div class="arithmatex">\\[{_tex(m.group(1))}\\]</div>', content)
    content = _INLINE.sub(lambda m: f'<span class="arithmatex">\\({_tex(m.group(1))}\\)</span>', content)
    return _ROLE.sub(r"<code>\1</code>", content)
