"""The self-contained HTML report of a certificate, its inline SVG figures and the report index."""
from verify.report._figures import (
    FigureInputs as FigureInputs,
    refinement_figure as refinement_figure,
    svg_text as svg_text,
)
from verify.report._presentation import build_figures as build_figures
from verify.report._html import (
    INDEX_MARK as INDEX_MARK,
    REPORT_MARK as REPORT_MARK,
    check_output_path as check_output_path,
    is_report_of as is_report_of,
    render_html as render_html,
    render_index as render_index,
    render_report as render_report,
    report_from_model_file as report_from_model_file,
    require_same_model as require_same_model,
    write_report as write_report,
)
